# Dependencies image of app (device + edge) and eval: the base rootfs + /opt/venv with one
# requirement set (docker/requirements/<set>.txt, pins from requirements.lock), installed
# offline from the host-built wheelhouse. Tagged adaptslam-<name>-deps:<hash of the inputs>
# by scripts/build-images.sh, so it is rebuilt only when the lock/requirements change; the
# project itself is added on top by final.Dockerfile.
ARG BASE
FROM ${BASE} AS install
COPY wheels /wheels
RUN python3 -m venv /opt/venv && \
    env -i PATH=/opt/venv/bin:/usr/bin:/bin HOME=/root /opt/venv/bin/pip install -q \
      --no-index --no-cache-dir --disable-pip-version-check --find-links /wheels \
      -r /wheels/requirements.txt

FROM ${BASE}
COPY --from=install /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    ADAPTSLAM_SHARED=/shared ADAPTSLAM_CACHE=/cache ADAPTSLAM_RESULTS=/results \
    NUMBA_CACHE_DIR=/opt/numba-cache
ENTRYPOINT ["/usr/local/bin/entrypoint.sh"]
CMD ["adaptslam", "--help"]
