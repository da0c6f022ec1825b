# The whole formation system as containers: one Zenoh router and every role as its own service.
#
#   mkdir -p runs                        # the recorder writes runs/<run-id>.rrd here, the planner
#                                        # any plan request it could not answer to runs/failed-requests/
#   docker compose up --build            # Ctrl-C (or `docker compose down`) stops everything
#   FORMATION_SPEED=4 docker compose up  # any ${VAR:-default} below can be set the same way or in .env
#
# The mission is done when the world logs a `goal_reached` event and the leader's status becomes
# `reached`; the processes then keep running until they are stopped. Follow them with
# `docker compose logs -f leader world`.
#
# Adding followers (a scenario with another team size N): the followers are agents 1..N-1, one
# service each. Set FORMATION_SCENARIO to the scenario, then copy a follower service and change its
# name and its --id so that exactly the ids 1..N-1 exist (N = 6 for narrow_passage: 1..5). For
# N = 8, add
#
#   follower-6:
#     <<: *formation
#     command: ["follower", "--id", "6"]
#   follower-7:
#     <<: *formation
#     command: ["follower", "--id", "7"]
#
# and for a smaller N remove the followers with ids >= N: a follower whose id is not in 1..N-1
# exits with code 2. The leader waits up to 10 s for every follower of the scenario, then plans for
# the ones that are there and takes the others in when they come (docs/runtime.md, Faults).
#
# Running services on several hosts: every service only needs to reach the router. Publish the
# router's port on the router's host (FORMATION_ROUTER_BIND=0.0.0.0 below; this opens an
# unauthenticated Zenoh router to that network), then on another host start the services you
# want there against it, without a local router:
#
#   FORMATION_CONNECT=tcp/<router-host>:7447 docker compose up --no-deps leader follower-1
#
# and leave those services out of the `docker compose up` on the router's host (name the ones to
# start there). All hosts must use the same FORMATION_FLEET and the same scenario file.
# Several systems can share one router with different FORMATION_FLEET names.

name: formation-nav

# Shared by every formation service: the image built from the Dockerfile, the router endpoint,
# the fleet and the scenario (each overridable from the shell or a .env file).
x-formation: &formation
  image: ${FORMATION_IMAGE:-formation-nav:latest}
  build:
    context: .
    dockerfile: Dockerfile
  init: true # forwards SIGTERM to `formation` and reaps children
  restart: on-failure # e.g. a client that gave up waiting for its router (exit 1) is restarted
  depends_on:
    - router
  environment: &formation-env
    FORMATION_CONNECT: ${FORMATION_CONNECT:-tcp/router:7447}
    FORMATION_MODE: client
    FORMATION_FLEET: ${FORMATION_FLEET:-default}
    FORMATION_SCENARIO: ${FORMATION_SCENARIO:-/app/scenarios/narrow_passage.toml}
    FORMATION_CONNECT_TIMEOUT: ${FORMATION_CONNECT_TIMEOUT:-30}

services:
  # The official Eclipse Zenoh router; keep its version in the client's range (pyproject.toml:
  # eclipse-zenoh>=1.10,<1.11). Its entrypoint runs zenohd with the arguments below.
  router:
    image: eclipse/zenoh:1.10.1
    command: ["--config", "/etc/zenoh/zenohd.json5", "--no-multicast-scouting"]
    volumes:
      - ./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      # Only this host by default; FORMATION_ROUTER_BIND=0.0.0.0 lets agents on other hosts in.
      - "${FORMATION_ROUTER_BIND:-127.0.0.1}:${FORMATION_ROUTER_PORT:-7447}:7447"
    init: true
    restart: unless-stopped

  world:
    <<: *formation
    command: ["world"]
    environment:
      <<: *formation-env
      FORMATION_SPEED: ${FORMATION_SPEED:-1}
      FORMATION_LOCKSTEP: ${FORMATION_LOCKSTEP:-0}
      # a restarted world container resumes the run from its snapshot here;
      # `docker compose down -v` deletes the volume, and the next `up` starts the scenario afresh
      FORMATION_STATE: /app/state/world.msgpack
    volumes:
      - world-state:/app/state

  planner:
    <<: *formation
    command: ["planner"]
    # writes failed plan requests into ./runs (as the recorder does; the same owner)
    user: "${FORMATION_UID:-1000}:${FORMATION_GID:-1000}"
    volumes:
      - ./runs:/app/runs
    environment:
      <<: *formation-env
      FORMATION_PLANNER_WORKERS: ${FORMATION_PLANNER_WORKERS:-2}
      # every request answered without a plan is kept here (at most 50 per planner process), to
      # replay on the host with `formation plan --request runs/failed-requests/<file>`; empty: none
      FORMATION_KEEP_FAILED: ${FORMATION_KEEP_FAILED-/app/runs/failed-requests}
      # each search's tree for the run's recording: set FORMATION_RUN_ID (the recorder's too) and a
      # folder, e.g. FORMATION_PLANNER_RRD_DIR=/app/runs; each planner process writes
      # planner-<pid>.rrd there: open them beside the recorder's (`rerun runs/<id>.rrd
      # runs/planner-*.rrd`) or merge them (`rerun rrd merge`); empty: none
      FORMATION_PLANNER_RRD_DIR: ${FORMATION_PLANNER_RRD_DIR:-}
      FORMATION_RUN_ID: ${FORMATION_RUN_ID:-}

  leader:
    <<: *formation
    command: ["leader"]
    environment:
      <<: *formation-env
      FORMATION_ALGORITHM: ${FORMATION_ALGORITHM:-} # empty: the scenario's planner
      FORMATION_REPLAN_PERIOD: ${FORMATION_REPLAN_PERIOD:-0}
      FORMATION_REFINE: ${FORMATION_REFINE:-2} # wall seconds RRT* refines its first solution while the team holds

  recorder:
    <<: *formation
    command: ["recorder"]
    # The owner of ./runs on the host (create it first, or Docker creates it owned by root).
    user: "${FORMATION_UID:-1000}:${FORMATION_GID:-1000}"
    stop_grace_period: 30s # time to flush the recording on `docker compose stop`
    volumes:
      - ./runs:/app/runs
    environment:
      <<: *formation-env
      FORMATION_OUT: /app/runs
      FORMATION_RUN_ID: ${FORMATION_RUN_ID:-} # empty: <time>-<scenario>

  # Followers 1..N-1 of the scenario (N = 6 for narrow_passage); see the top of this file.
  follower-1:
    <<: *formation
    command: ["follower", "--id", "1"]
  follower-2:
    <<: *formation
    command: ["follower", "--id", "2"]
  follower-3:
    <<: *formation
    command: ["follower", "--id", "3"]
  follower-4:
    <<: *formation
    command: ["follower", "--id", "4"]
  follower-5:
    <<: *formation
    command: ["follower", "--id", "5"]

volumes:
  world-state: {} # the world's snapshot (see the world service)
