# The runnable image: a dependencies image (deps.Dockerfile / netem-deps.Dockerfile, which also
# set ENV/ENTRYPOINT/CMD) + one COPY of root/, staged by scripts/build-images.sh:
#   /opt/venv/lib/python3.11/site-packages/  the project wheel, unpacked (pure Python)
#   /opt/venv/bin/adaptslam                  the entry point
#   /usr/local/bin/entrypoint.sh, healthcheck.sh, /usr/local/lib/adaptslam/netem_shim.py
# One COPY layer; where numba is installed (app image) one RUN compiles the selection and
# tracking kernels into NUMBA_CACHE_DIR (/opt/numba-cache), so a device never compiles at run time (≈15 s).
ARG DEPS
FROM ${DEPS}
COPY root/ /
RUN if /opt/venv/bin/python -c 'import numba' 2>/dev/null; then \
      /opt/venv/bin/python -c 'from slam import track_kernels as t; from slam.selection import kernels as k; print(f"numba kernels compiled in {k.warm_up() + t.warm_up():.1f} s")'; \
    fi
