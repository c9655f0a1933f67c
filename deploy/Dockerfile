# One image for every cmarl role (router, topology, env, recorder, agent).
#
# Built by deploy/build.sh. BASE defaults to the image deploy/build-base.sh makes from Debian
# packages (no registry needed); where a registry is reachable, the standard image works:
#   docker build -f deploy/Dockerfile --build-arg BASE=python:3.11-slim -t cmarl:latest .
# Python packages come from deploy/wheelhouse, gathered on the host with pip: the build itself
# needs no network. The dependencies are one layer, cached while they hold; the scripts and
# cmarl's own wheel come after it, so that a change of either rebuilds only the last steps.
ARG BASE=cmarl-base:bookworm
FROM ${BASE}
ENV PATH=/opt/cmarl/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    CMARL_HEALTH_FILE=/tmp/cmarl-health
ENTRYPOINT ["/bin/sh", "/usr/local/bin/cmarl-entrypoint"]
CMD ["agent"]
COPY deploy/wheelhouse/deps/ /tmp/deps/
RUN python3 -m venv /opt/cmarl \
 && /opt/cmarl/bin/python -m pip install --no-index --find-links /tmp/deps --no-cache-dir \
      -r /tmp/deps/requirements.txt \
 && rm -rf /tmp/deps \
 && mkdir -p /runs /config /var/lib/cmarl
COPY deploy/entrypoint.sh /usr/local/bin/cmarl-entrypoint
COPY deploy/health.sh /usr/local/bin/cmarl-health
COPY deploy/wheelhouse/cmarl/ /tmp/cmarl/
RUN /opt/cmarl/bin/python -m pip install --no-index --no-deps --no-cache-dir /tmp/cmarl/*.whl \
 && rm -rf /tmp/cmarl
