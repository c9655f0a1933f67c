# One image for every cmarl role (router, topology, env, recorder, agent).
#
# Built by deploy/build.sh. BASE defaults to the image deploy/build-base.sh makes from Debian
# packages (no registry needed); where a registry is reachable, the standard image works:
#   docker build -f deploy/Dockerfile --build-arg BASE=python:3.11-slim -t cmarl:latest .
# Python dependencies come from deploy/wheelhouse, gathered on the host with pip: the build
# itself needs no network.
ARG BASE=cmarl-base:bookworm
FROM ${BASE}
COPY deploy/wheelhouse/ /tmp/wheels/
RUN python3 -m venv /opt/cmarl \
 && /opt/cmarl/bin/python -m pip install --no-index --find-links /tmp/wheels --no-cache-dir cmarl \
 && rm -rf /tmp/wheels \
 && mkdir -p /runs /config /var/lib/cmarl
COPY deploy/entrypoint.sh /usr/local/bin/cmarl-entrypoint
COPY deploy/health.sh /usr/local/bin/cmarl-health
ENV PATH=/opt/cmarl/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    CMARL_HEALTH_FILE=/tmp/cmarl-health
ENTRYPOINT ["/bin/sh", "/usr/local/bin/cmarl-entrypoint"]
CMD ["agent"]
