# The main job of `make demo`: a UV-mapped 2x2 quad with procedural maps, rendered by
# Mitsuba 3 (10 cameras x 3 point lights, one light at a time), fitted back,
# exported and shown in the real-time viewer. Every key is documented in
# `invrender config` (invrender/config.py).
name: demo
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.02
  roughness_range: [0.15, 0.8]
  seed: 0
material:
  model: lambert_ggx
  constants: {k_s: 0.2}
render:
  views: 10
  test_views: 2
  width: 256
  height: 256
  spp: 256
fit:
  render: {supersample: 2}
  # stopping: 30 s from the start of the fit (set-up included), or convergence, or 1000
  # steps. The default budget is 120 s; on this dataset 30 s gives the maps of 1000
  # steps (README, "Measured figures"). `fit.stop.max_steps=300 fit.stop.time_budget_s=0`
  # fixes the step count
  stop: {time_budget_s: 30}
