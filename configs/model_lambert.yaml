# Example config for the 'lambert' material model: configs/demo.yaml with
# material.model = lambert: Lambert: albedo/pi.
# Fitted maps: albedo [3] in [0, 1].
name: model_lambert
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.02
  roughness_range: [0.15, 0.8]
  seed: 0
material:
  model: lambert
render:
  views: 10
  test_views: 2
  width: 256
  height: 256
  spp: 256
fit:
  render: {supersample: 2}
  # stopping: the demo's (configs/demo.yaml): 30 s from the start of the fit, or
  # convergence, or 1000 steps; the default budget is 120 s
  stop: {time_budget_s: 30}
