# The secure deployment (docs/security.md): mutual TLS between every service and the router, and
# the router's access control by certificate common name. Layer it over docker-compose.yml:
#
#   bash scripts/make-certs.sh certs 5          # once: CA, router and one certificate per role
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
#
# deploy/zenohd-secure.json5 is `formation secure-config` for the paths below (certificates of
# follower-1..8 are known to it; regenerate it with --followers N for more).
# Services on other hosts: give each host ca.pem and only its own role's certificate and key.

x-secure-env: &secure-env
  FORMATION_CONNECT: ${FORMATION_CONNECT:-tls/router:7447}
  FORMATION_TLS_CA: /certs/ca.pem

services:
  router:
    command: ["--config", "/etc/zenoh/zenohd-secure.json5"]
    volumes:
      - ./deploy/zenohd-secure.json5:/etc/zenoh/zenohd-secure.json5:ro
      - ./certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ./certs/router.pem:/etc/zenoh/certs/router.pem:ro
      - ./certs/router.key:/etc/zenoh/certs/router.key:ro

  world:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/world.pem, FORMATION_TLS_KEY: /certs/world.key}
    volumes: [./certs:/certs:ro]
  planner:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/planner.pem, FORMATION_TLS_KEY: /certs/planner.key}
    volumes: [./certs:/certs:ro]
  leader:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/leader.pem, FORMATION_TLS_KEY: /certs/leader.key}
    volumes: [./certs:/certs:ro]
  recorder:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/recorder.pem, FORMATION_TLS_KEY: /certs/recorder.key}
    volumes: [./certs:/certs:ro]
  follower-1:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/follower-1.pem, FORMATION_TLS_KEY: /certs/follower-1.key}
    volumes: [./certs:/certs:ro]
  follower-2:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/follower-2.pem, FORMATION_TLS_KEY: /certs/follower-2.key}
    volumes: [./certs:/certs:ro]
  follower-3:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/follower-3.pem, FORMATION_TLS_KEY: /certs/follower-3.key}
    volumes: [./certs:/certs:ro]
  follower-4:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/follower-4.pem, FORMATION_TLS_KEY: /certs/follower-4.key}
    volumes: [./certs:/certs:ro]
  follower-5:
    environment: {<<: *secure-env, FORMATION_TLS_CERT: /certs/follower-5.pem, FORMATION_TLS_KEY: /certs/follower-5.key}
    volumes: [./certs:/certs:ro]
