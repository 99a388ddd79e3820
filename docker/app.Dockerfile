# device + edge image: the base rootfs + a venv with docker/requirements/app.txt + the project.
# Built by scripts/build-images.sh (context: wheels/, dist/, entrypoint.sh, healthcheck.sh).
ARG BASE
FROM ${BASE} AS deps
COPY wheels /wheels
RUN python3 -m venv /opt/venv && \
    env -i PATH=/opt/venv/bin:/usr/bin:/bin HOME=/root /opt/venv/bin/pip install -q \
      --no-index --no-cache-dir --disable-pip-version-check --find-links /wheels \
      -r /wheels/requirements.txt

FROM ${BASE}
COPY --from=deps /opt/venv /opt/venv
COPY dist /tmp/dist
RUN env -i PATH=/opt/venv/bin:/usr/bin:/bin HOME=/root /opt/venv/bin/pip install -q \
      --no-index --no-cache-dir --disable-pip-version-check --no-deps /tmp/dist/*.whl && \
    rm -rf /tmp/dist && /opt/venv/bin/adaptslam --help >/dev/null
COPY entrypoint.sh healthcheck.sh /usr/local/bin/
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    ADAPTSLAM_SHARED=/shared ADAPTSLAM_CACHE=/cache ADAPTSLAM_RESULTS=/results
ENTRYPOINT ["/usr/local/bin/entrypoint.sh"]
CMD ["adaptslam", "--help"]
