# The runnable image: a dependencies image (deps.Dockerfile / netem-deps.Dockerfile, which also
# set ENV/ENTRYPOINT/CMD) + one COPY of root/, staged by scripts/build-images.sh:
#   /opt/venv/lib/python3.11/site-packages/  the project wheel, unpacked (pure Python)
#   /opt/venv/bin/adaptslam                  the entry point
#   /usr/local/bin/entrypoint.sh, healthcheck.sh, /usr/local/lib/adaptslam/netem_shim.py
# One layer and no RUN step, so a source change rebuilds in seconds.
ARG DEPS
FROM ${DEPS}
COPY root/ /
