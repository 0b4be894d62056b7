// Mesh fragment shader: the technique picks the uv and the shading normal, then
// lambert_ggx under the point lights. Output: linear radiance, alpha 1 (coverage).
// `#include <technique>` is replaced by the chosen technique's file (runtime.py).

#include "common.glsl"
#include "lambert_ggx.glsl"
#include "point_lights.glsl"
#include <technique>

out vec4 frag_color;

void main() {
    Frame f = surface_frame();
    vec3 v = normalize(u_eye - v_position);
    Surface s = technique(f, v);
    vec3 albedo = texture(u_albedo, s.uv).rgb;
    float roughness = texture(u_roughness, s.uv).r;
    vec3 radiance = shade_point_lights(v_position, s.normal, f.N, v, albedo, roughness);
    frag_color = vec4(radiance, 1.0);
}
