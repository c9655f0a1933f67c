# cmarl as containers (Compose Specification; docker compose v2 and docker-compose 1.29).
#
#   deploy/build.sh                                   # images: base from Debian, wheels from PyPI
#   CMARL_AGENTS=5 docker compose -f deploy/compose.yaml up --scale agent=5
#
# The run directory appears in ${CMARL_RUNS_DIR:-deploy/runs}/<CMARL_RUN>/ (bind mount).
x-cmarl: &cmarl
  image: ${CMARL_IMAGE:-cmarl:latest}
  init: true
  environment:
    CMARL_RUN: ${CMARL_RUN:-compose}
    CMARL_PRESET: ${CMARL_PRESET:-}
    CMARL_AGENTS: ${CMARL_AGENTS:-5}
    CMARL_STEPS: ${CMARL_STEPS:-}
    CMARL_SEED: ${CMARL_SEED:-0}
    CMARL_SET: ${CMARL_SET:-}
    CMARL_CONNECT: ${CMARL_CONNECT:-}
  volumes:
    - ${CMARL_RUNS_DIR:-./runs}:/runs
    - ${CMARL_CONFIG_DIR:-./config}:/config:ro
  healthcheck:
    test: ["CMD", "/bin/sh", "/usr/local/bin/cmarl-health"]
    interval: 2s
    timeout: 3s
    retries: 10
    start_period: 60s
  restart: "no"

services:
  router:
    <<: *cmarl
    command: ["router"]
    # the peers go on without it, and reconnect once it is back (docs/membership.md); it
    # exits 0 on the run's Stop, and is not restarted then
    restart: on-failure
    ports:
      - "127.0.0.1:${CMARL_ROUTER_PORT:-7447}:7447"
  topology:
    <<: *cmarl
    command: ["topology"]
    # it resumes from its checkpoint in the container's own /var/lib/cmarl, which a restart
    # keeps and `compose down` removes; the agents have weights ahead meanwhile
    restart: on-failure:3
    depends_on:
      router:
        condition: service_healthy
  env:
    <<: *cmarl
    command: ["env"]
    # resumes the game where it stood (as the topology); the agents wait a round deadline
    restart: on-failure:3
    depends_on:
      topology:
        condition: service_healthy
  recorder:
    <<: *cmarl
    command: ["recorder"]
    # continues metrics.csv from its checkpoint in /var/lib/cmarl; the environment holds its
    # step while the recorder is away, and the agents send their reports again
    restart: on-failure:3
    depends_on:
      router:
        condition: service_healthy
  agent:
    <<: *cmarl
    command: ["agent"]
    depends_on:
      topology:
        condition: service_healthy
