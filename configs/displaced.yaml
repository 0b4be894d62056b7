# Truly displaced ground truth: the demo's quad with its height applied to a finely
# subdivided mesh, so Mitsuba 3 renders real relief (shadows, silhouettes, parallax)
# instead of a normal map. The height is deep enough that a normal map is visibly
# wrong at the grazing views (elevations are measured from the quad's plane: 10-15
# degrees is 75-80 degrees from its normal). The dataset keeps the flat base mesh and
# the true maps, as the fit and the viewer expect. Every key is documented in
# `invrender config` (invrender/config.py).
name: displaced
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.1
  roughness_range: [0.15, 0.8]
  seed: 0
  surface: displaced
  displacement_texels_per_edge: 1.0
material:
  model: lambert_ggx
  constants: {k_s: 0.2}
render:
  views: 8
  test_views: 2
  width: 128
  height: 128
  elevations_deg: [10.0, 15.0, 45.0, 80.0]
  spp: 64
fit:
  render: {supersample: 2}
