# `rangeteach demo --config deploy/demo-drow3.yaml`: the demo with the shipped DROW3 on the
# edge and in the channel instead of the student (DemoConfig in demo/cli.py). On a CPU
# without bf16 units DROW3 detects about one scan in a hundred here and its rounds get
# 20-40 updates (README, "What `make demo` does").
init_model: models/drow3-drow-like/model
trainer_config: deploy/demo-trainer-drow3.yaml
edge_config: deploy/demo-edge-drow3.yaml
