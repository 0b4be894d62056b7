# Example config for the 'phong' material model: configs/demo.yaml with
# material.model = phong: classic OpenGL Phong (k_d, k_s (R.V)^n / (N.L)) / pi.
# Fitted maps: albedo [3] in [0, 1], specular [3] in [0, 1], shininess [1] in [1, 2000] (log).
name: model_phong
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.02
  roughness_range: [0.15, 0.8]
  seed: 0
material:
  model: phong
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
