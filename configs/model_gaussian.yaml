# Example config for the 'gaussian' material model: configs/demo.yaml with
# material.model = gaussian: (1 - k_s) Lambert + k_s Gaussian microfacet (V-cavity, Fresnel 1).
# Fitted maps: albedo [3] in [0, 1], roughness [1] in [0.02, 1].
# Constants: k_s (model default 0.2).
name: model_gaussian
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.02
  roughness_range: [0.15, 0.8]
  seed: 0
material:
  model: gaussian
  constants: {k_s: 0.2}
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
