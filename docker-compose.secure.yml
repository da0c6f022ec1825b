# The secure deployment (docs/security.md): mutual TLS between every service and the router, the
# router's access control by certificate common name (<role>.<fleet>), and each service holding only
# its own certificate. Layer it over docker-compose.yml:
#
#   bash scripts/make-certs.sh certs 5          # once: the CA (ca.key stays in certs/), router/, default/<role>/
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
#
# deploy/zenohd-secure.json5 is `formation secure-config --fleet default --followers 8` for the
# paths below (regenerate it with --followers N for more, --fleet for each fleet of a shared router).
# Every service mounts one folder, certs/<fleet>/<role>/: the CA's certificate, its own certificate
# and key; the router mounts certs/router/. No container sees the CA's key or another role's key.

x-secure-env: &secure-env
  FORMATION_CONNECT: ${FORMATION_CONNECT:-tls/router:7447}
  FORMATION_TLS_CA: /certs/ca.pem
  FORMATION_TLS_CERT: /certs/cert.pem
  FORMATION_TLS_KEY: /certs/key.pem

services:
  router:
    command: ["--config", "/etc/zenoh/zenohd-secure.json5"]
    volumes:
      - ./deploy/zenohd-secure.json5:/etc/zenoh/zenohd-secure.json5:ro
      - ./certs/router:/etc/zenoh/certs:ro

  world:
    environment: *secure-env
    volumes: [./certs/default/world:/certs:ro]
  planner:
    environment: *secure-env
    volumes: [./certs/default/planner:/certs:ro]
  leader:
    environment: *secure-env
    volumes: [./certs/default/leader:/certs:ro]
  recorder:
    environment: *secure-env
    volumes: [./certs/default/recorder:/certs:ro]
  follower-1:
    environment: *secure-env
    volumes: [./certs/default/follower-1:/certs:ro]
  follower-2:
    environment: *secure-env
    volumes: [./certs/default/follower-2:/certs:ro]
  follower-3:
    environment: *secure-env
    volumes: [./certs/default/follower-3:/certs:ro]
  follower-4:
    environment: *secure-env
    volumes: [./certs/default/follower-4:/certs:ro]
  follower-5:
    environment: *secure-env
    volumes: [./certs/default/follower-5:/certs:ro]
