# A secure run: layer this file over compose.yaml, after writing the run's credentials.
#
#   cmarl secure init deploy/secure --run compose --host router --listen tls/0.0.0.0:7447 \
#     --mounted-at /secure --max-agents 10
#   docker compose -f deploy/compose.yaml -f deploy/compose.secure.yaml up --scale agent=5
#
# Each service mounts only its own identity (the agents: the pool of agent identities, each
# container taking a free one); the router, its key, the password dictionary and the ACL.
# The run id of the credentials must be the run's CMARL_RUN.
services:
  router:
    environment: {CMARL_SECURE: "1"}
    volumes:
      - ${CMARL_SECURE_DIR:-./secure}/router:/secure/router:ro
      - ${CMARL_SECURE_DIR:-./secure}/ca.pem:/secure/ca.pem:ro
      # for `compose exec router cmarl-entrypoint status`: the read-only observer identity
      - ${CMARL_SECURE_DIR:-./secure}/observer:/secure/observer:ro
  topology:
    environment: {CMARL_SECURE: "1"}
    volumes: ["${CMARL_SECURE_DIR:-./secure}/topology:/secure/topology:ro"]
  env:
    environment: {CMARL_SECURE: "1"}
    volumes: ["${CMARL_SECURE_DIR:-./secure}/env:/secure/env:ro"]
  recorder:
    environment: {CMARL_SECURE: "1"}
    volumes: ["${CMARL_SECURE_DIR:-./secure}/recorder:/secure/recorder:ro"]
  agent:
    environment: {CMARL_SECURE: "1"}
    volumes: ["${CMARL_SECURE_DIR:-./secure}/agents:/secure/agents:ro"]
