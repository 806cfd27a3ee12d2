# trainer-service for a GPU box (x86_64). torch's PyPI wheel for Linux x86_64 is the CUDA
# build; the host gives the driver (docker run --gpus all, or the compose file's deploy
# section). Build from the repository root:
#   docker build -f deploy/containers/trainer.Dockerfile -t rangeteach-trainer .
FROM python:3.11-slim-bookworm

# Named volumes mounted on these directories start with their owner: the service's user.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/rangeteach rangeteach \
    && mkdir -p /var/lib/rangeteach/keys /var/lib/rangeteach/trainer /var/lib/rangeteach/cache \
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
# Every package pinned and hashed (make locks), torch at the Makefile's pin (its CUDA build).
RUN /opt/rangeteach/bin/pip install --no-cache-dir --require-hashes -r deploy/locks/trainer.txt \
    && /opt/rangeteach/bin/pip install --no-cache-dir --no-deps ".[trainer,onnx]"

ENV RANGETEACH_TRAINER_DATA_DIR=/var/lib/rangeteach/trainer \
    RANGETEACH_TRAINER_INIT_MODEL=/opt/rangeteach/models/drow3-drow-like/model \
    XDG_CACHE_HOME=/var/lib/rangeteach/cache
USER rangeteach
# Registry, spool and logs: keep them on a volume, they are the trainer's state.
VOLUME ["/var/lib/rangeteach/trainer"]
ENTRYPOINT ["/opt/rangeteach/bin/trainer-service"]
# A site's own config: mount it and pass --config /etc/rangeteach/trainer.yaml.
CMD ["--config", "deploy/trainer.yaml"]
