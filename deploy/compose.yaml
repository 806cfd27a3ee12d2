# A router, a trainer and a simulated robot, each in its own container, meeting only through
# the router (run from the repository root):
#   docker compose -f deploy/compose.yaml up --build
# The trainer trains on CPU here; on a GPU box uncomment its `deploy:` section. Operators
# reach the registry through the router's published port: rangeteach models list
# --channel jrdb-like --connect tcp/localhost:7447
name: rangeteach

services:
  router:
    image: eclipse/zenoh:1.10.2   # the zenohd of the eclipse-zenoh pin (1.10.x)
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: on-failure

  keys:   # once: the trainer's and the robot's key pairs, on the shared keys volume
    build: { context: .., dockerfile: deploy/containers/trainer.Dockerfile }
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        cd /var/lib/rangeteach/keys &&
        { test -f trainer.key || /opt/rangeteach/bin/trainer-service --generate-key . ; } &&
        { test -f sim1.key || /opt/rangeteach/bin/edge-agent --robot sim1 --generate-key . ; }
    volumes:
      - keys:/var/lib/rangeteach/keys

  trainer:
    build: { context: .., dockerfile: deploy/containers/trainer.Dockerfile }
    depends_on:
      router: { condition: service_started }
      keys: { condition: service_completed_successfully }
    command:
      - --config
      - deploy/trainer.yaml
      - --zenoh-config
      - deploy/zenoh-client.json5
      - --connect
      - tcp/router:7447
      - --signing-key
      - /var/lib/rangeteach/keys/trainer.key
      - --robot-key
      - sim1=/var/lib/rangeteach/keys/sim1.pub
      - --device
      - cpu
    volumes:
      - keys:/var/lib/rangeteach/keys:ro
      - trainer:/var/lib/rangeteach/trainer
    restart: on-failure
    healthcheck:   # /healthz of deploy/trainer.yaml's metrics (loopback, inside the container)
      test: ["CMD", "/opt/rangeteach/bin/python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9465/healthz')"]
      interval: 30s
      start_period: 120s
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{ driver: nvidia, count: all, capabilities: [gpu] }]
    # shm_size: 8gb   # rounds.processes > 1 on GPUs: nccl's processes share memory

  robot:
    build: { context: .., dockerfile: deploy/containers/edge.Dockerfile }
    depends_on:
      trainer: { condition: service_started }
    environment:
      RANGETEACH_EDGE_ZENOH__LISTEN: "[]"   # a client listens on nothing
    command:
      - --config
      - deploy/edge.yaml
      - --robot
      - sim1
      - --zenoh-config
      - deploy/zenoh-client.json5
      - --connect
      - tcp/router:7447
      - --trusted-key
      - /var/lib/rangeteach/keys/trainer.pub
      - --signing-key
      - /var/lib/rangeteach/keys/sim1.key
    volumes:
      - keys:/var/lib/rangeteach/keys:ro
      - robot:/var/lib/rangeteach/edge
    restart: on-failure
    healthcheck:   # /healthz of deploy/edge.yaml's metrics
      test: ["CMD", "/opt/rangeteach/bin/python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9464/healthz')"]
      interval: 30s
      start_period: 60s

volumes:
  keys:
  trainer:
  robot:
