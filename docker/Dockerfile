# Hullwatch: simulator, companions, ground station and Zenoh router in one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t hullwatch .
# Every dependency is installed at build time; nothing is fetched when a container runs.
FROM python:3.11.13-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Only what `pip install "./[gcs]"` needs (pyproject's readme is README.md); tests and docs stay
# out. The gcs extra (rich, matplotlib) is for the monitor; the other services do not use it.
WORKDIR /tmp/hullwatch
COPY pyproject.toml README.md ./
COPY estimator ./estimator
COPY vehicle_sim ./vehicle_sim
COPY gcs ./gcs
RUN pip install --no-cache-dir "./[gcs]" \
    && rm -rf /tmp/hullwatch

# A fixed uid/gid so that bind-mounted run folders get a predictable owner.
RUN groupadd --gid 10001 hullwatch \
    && useradd --uid 10001 --gid hullwatch --create-home --shell /usr/sbin/nologin hullwatch
USER 10001:10001
WORKDIR /home/hullwatch

# MAVLink: companion links 14540+, GCS 14550, command port 18570 (UDP); Zenoh router 7447 (TCP).
EXPOSE 7447/tcp 14540-14542/udp 14550/udp 18570/udp

CMD ["hullwatch-gcs", "--help"]
