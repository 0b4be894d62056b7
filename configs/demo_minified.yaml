# Strong minification: 256x256 maps seen by low cameras at 128x128, so far texels are
# many times smaller than a pixel. Fit it twice to see what mipmapping does:
#   invrender run configs/demo_minified.yaml                 (fit.mip: linear, default)
#   invrender run configs/demo_minified.yaml name=demo_minified_bilinear fit.mip=none
# experiments/minification/ has the comparison.
name: demo_minified
output_dir: runs
scene:
  mesh: quad
  map_resolution: 256
  height_scale: 0.02
material:
  model: lambert_ggx
  k_s: 0.2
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
  steps: 120
  supersample: 2
