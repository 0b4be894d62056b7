# Example config for the 'principled' material model: configs/demo.yaml with
# material.model = principled: Mitsuba 3 principled, opaque subset (base colour, roughness, metallic, specular).
# Fitted maps: base_color [3] in [0, 1], roughness [1] in [0.02, 1], metallic [1] in [0, 1].
# Constants: specular (model default 0.5).
name: model_principled
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.02
  roughness_range: [0.15, 0.8]
  seed: 0
material:
  model: principled
  constants:
    specular: 0.5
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
