# Strong minification: 256x256 maps seen by low cameras at 128x128 (2x2 samples per
# pixel in the fit), so far texels are up to 11x smaller than a sub-pixel and a far
# pixel covers about 3 x 20 texels. The material is diffuse (k_s = 0) with a shallow
# normal map, so the shading model is not the bottleneck and the comparison is about
# the albedo lookups. Fit it twice to see what mipmapping does:
#   invrender run configs/demo_minified.yaml                 (fit.render.texture.mip: linear, default)
#   invrender fit configs/demo_minified.yaml fit.render.texture.mip=none --out runs/demo_minified/fit_bilinear
# experiments/minification/ has the comparison.
name: demo_minified
output_dir: runs
scene:
  mesh: quad
  map_resolution: 256
  height_scale: 0.003
material:
  model: lambert_ggx
  constants: {k_s: 0.0}     # diffuse: the roughness map is not seen (its scores mean nothing here)
render:
  views: 10
  test_views: 2
  width: 128
  height: 128
  fov_deg: 30.0
  radius: 4.5
  elevations_deg: [10.0, 14.0, 18.0, 24.0]
  spp: 256
fit:
  stop: {max_steps: 120, time_budget_s: 0}
  render: {supersample: 2}
  threads: 1   # the shared 2-core machine: one thread per fit is the fastest there
