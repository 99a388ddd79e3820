# Dependencies image of netem (the router): the base rootfs + /opt/venv with
# docker/requirements/netem.txt and netfilterqueue, which has no manylinux wheel: built here
# from its sdist against Debian's libnetfilter-queue-dev with Debian's cython3 (the sdist's
# pre-generated _impl.c predates Python 3.11, so it is deleted and regenerated). Runtime:
# libnetfilter-queue1 is in the base. The build stage needs the Debian mirror (apt).
ARG BASE
FROM ${BASE} AS nfq
RUN apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
      --no-install-recommends gcc libc6-dev python3-dev libnetfilter-queue-dev cython3 >/dev/null && \
    rm -rf /var/lib/apt/lists/*
COPY sdist /sdist
RUN python3 -m venv --system-site-packages /build && \
    env -i PATH=/build/bin:/usr/bin:/bin HOME=/root /build/bin/pip install -q --no-index \
      --no-cache-dir --disable-pip-version-check --find-links /sdist/tools setuptools wheel && \
    mkdir /src && tar -C /src --strip-components=1 -xzf /sdist/*.tar.gz && \
    rm -f /src/netfilterqueue/_impl.c && \
    env -i PATH=/build/bin:/usr/bin:/bin HOME=/root /build/bin/pip wheel -q --no-index \
      --no-cache-dir --disable-pip-version-check --no-build-isolation --no-deps -w /out /src

FROM ${BASE} AS deps
COPY wheels /wheels
COPY --from=nfq /out /wheels
RUN python3 -m venv /opt/venv && \
    env -i PATH=/opt/venv/bin:/usr/bin:/bin HOME=/root /opt/venv/bin/pip install -q \
      --no-index --no-cache-dir --disable-pip-version-check --find-links /wheels \
      -r /wheels/requirements.txt && \
    /opt/venv/bin/python -c "import netfilterqueue"

FROM ${BASE}
COPY --from=deps /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    ADAPTSLAM_SHARED=/shared ADAPTSLAM_CACHE=/cache ADAPTSLAM_RESULTS=/results
ENTRYPOINT ["/usr/local/bin/entrypoint.sh"]
CMD ["adaptslam", "--help"]
