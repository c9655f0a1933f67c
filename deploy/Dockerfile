# One image for every cmarl role (router, topology, env, recorder, agent).
#
# Built by deploy/build.sh. BASE defaults to the image deploy/build-base.sh makes from Debian
# packages (no registry needed); where a registry is reachable, the standard image works:
#   docker build -f deploy/Dockerfile --build-arg BASE=python:3.11-slim -t cmarl:latest .
# Python packages come from deploy/wheelhouse, gathered on the host with pip: the build itself
# needs no network. The dependencies are one layer, cached while they hold; the scripts and
# cmarl's own wheel come after it, so that a change of either rebuilds only the last two steps.
ARG BASE=cmarl-base:bookworm
FROM ${BASE}
# the role is the first argument (default: agent); the entrypoint sets PATH, PYTHONUNBUFFERED
# and CMARL_HEALTH_FILE itself, which spares this builder two ENV/CMD steps of seconds each
ENTRYPOINT ["/bin/sh", "/usr/local/bin/cmarl-entrypoint"]
COPY deploy/wheelhouse/deps/ /tmp/deps/
# a venv without ensurepip's copy of pip (7 s of this step, compiled one file at a time): pip
# runs from its wheel and installs itself beside the dependencies; their own test suites are
# removed (a third of scipy's files), then the bytecode is compiled on every core
RUN python3 -m venv --without-pip /opt/cmarl \
 && pip_wheel=$(ls /tmp/deps/pip-*.whl | sort -V | tail -n 1) \
 && /opt/cmarl/bin/python "$pip_wheel/pip" install --no-index \
      --find-links /tmp/deps --no-cache-dir --no-compile -r /tmp/deps/requirements.txt pip \
 && find /opt/cmarl/lib/python3.11/site-packages -depth -type d -name tests \
      -exec rm -rf {} + \
 && /opt/cmarl/bin/python -m compileall -q -j 0 /opt/cmarl/lib >/dev/null \
 && rm -rf /tmp/deps \
 && mkdir -p /runs /config /var/lib/cmarl
# one COPY for cmarl's wheel and the two scripts (build.sh puts them side by side): each step of
# this builder costs seconds
COPY deploy/wheelhouse/cmarl/ /tmp/cmarl/
RUN /opt/cmarl/bin/python -m pip install --no-index --no-deps --no-cache-dir /tmp/cmarl/*.whl \
 && install -m 755 /tmp/cmarl/entrypoint.sh /usr/local/bin/cmarl-entrypoint \
 && install -m 755 /tmp/cmarl/health.sh /usr/local/bin/cmarl-health \
 && rm -rf /tmp/cmarl
