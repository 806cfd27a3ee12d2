# edge-agent for a robot, arm64 or x86_64 (torch's CPU wheels). Build from the repository
# root, for both architectures at once:
#   docker buildx build --platform linux/amd64,linux/arm64 \
#       -f deploy/containers/edge.Dockerfile -t rangeteach-edge .
# Run with the host's network where the robot's ROS 2 graph (rmw_zenoh) is local.
FROM python:3.11-slim-bookworm

ARG TORCH_VERSION=2.13.0
# x86_64's PyPI torch is the CUDA build (several GB): robots take the CPU index. arm64's
# PyPI wheel is the CPU build already.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

# Named volumes mounted on these directories start with their owner: the service's user.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/rangeteach rangeteach \
    && mkdir -p /var/lib/rangeteach/keys /var/lib/rangeteach/edge /var/lib/rangeteach/cache \
    && chown -R rangeteach:rangeteach /var/lib/rangeteach \
    && python -m venv /opt/rangeteach

WORKDIR /opt/rangeteach/src
COPY pyproject.toml README.md ./
COPY common common
COPY edge edge
COPY trainer trainer
COPY experiments experiments
COPY demo demo
COPY deploy deploy
COPY models /opt/rangeteach/models
# torch from its CPU index, then every other package pinned and hashed (make locks).
RUN /opt/rangeteach/bin/pip install --no-cache-dir --index-url "${TORCH_INDEX}" \
        "torch==${TORCH_VERSION}" \
    && /opt/rangeteach/bin/pip install --no-cache-dir --require-hashes -r deploy/locks/edge.txt \
    && /opt/rangeteach/bin/pip install --no-cache-dir --no-deps ".[edge,onnx]"

ENV RANGETEACH_EDGE_CACHE_DIR=/var/lib/rangeteach/edge/models \
    RANGETEACH_EDGE_LOG__DIRECTORY=/var/lib/rangeteach/edge/logs \
    RANGETEACH_EDGE_INITIAL_MODEL=/opt/rangeteach/models/student-drow-like/model \
    XDG_CACHE_HOME=/var/lib/rangeteach/cache
USER rangeteach
# The model cache (the committed version a restart runs), the outbox and the run logs.
VOLUME ["/var/lib/rangeteach/edge"]
ENTRYPOINT ["/opt/rangeteach/bin/edge-agent"]
# A site's own config: mount it and pass --config /etc/rangeteach/edge.yaml.
CMD ["--config", "deploy/edge.yaml"]
