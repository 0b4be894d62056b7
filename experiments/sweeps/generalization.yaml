# The generalization suite's six datasets at a 30-s budget, as Ray tasks:
#   .venv/bin/invrender sweep experiments/sweeps/generalization.yaml [--address ray://HOST:10001]
# (make the datasets first: .venv/bin/python experiments/generalization/make_datasets.py)
config: ../../configs/demo.yaml
datasets:
  - ../generalization/data/quad_flash
  - ../generalization/data/sphere_flash
  - ../generalization/data/torus_lights
  - ../generalization/data/blob_area
  - ../generalization/data/atlas_obj
  - ../generalization/data/quad_minified
grid:
  fit.stop.time_budget_s: [30]
  fit.stop.max_steps: [1000000]
out: ../../runs/sweep_generalization
workers: 2
tensorboard: true
