# The relief benchmark's dataset: the demo's quad with its height applied to a finely
# subdivided mesh (truly displaced, rendered by Mitsuba 3 with its shadows), so that
# the viewer's techniques can be compared with real relief. The height scale 0.1 on the
# 2 x 2 quad with 128^2 maps is 6.4 texels of depth. The last two cameras (held out)
# are at 12 and 16 degrees above the plane: 78 and 74 degrees from its normal. One
# light is low (about 20 degrees above the plane), so the relief casts shadows.
name: relief
output_dir: runs
scene:
  mesh: quad
  map_resolution: 128
  height_scale: 0.1
  roughness_range: [0.15, 0.8]
  seed: 0
  surface: displaced
material:
  model: lambert_ggx
  constants: {k_s: 0.2}
render:
  views: 10
  test_views: 2
  width: 256
  height: 256
  radius: 2.6
  elevations_deg: [20.0, 35.0, 50.0, 70.0, 85.0, 25.0, 40.0, 60.0, 12.0, 16.0]
  lights:
    - {position: [1.7, 1.6, 1.1], intensity: [7.0, 7.0, 7.0]}
    - {position: [-2.2, 0.8, 0.9], intensity: [9.0, 9.0, 9.0]}
    - {position: [0.3, 1.5, -1.8], intensity: [7.0, 7.0, 7.0]}
  spp: 128
fit:
  render: {supersample: 2}
