// Mesh fragment shader: the technique picks the uv and the shading normal, the model
// block reads the parameter maps there, then the model's BRDF under every light
// (lights.glsl: point, directional, area, volume and ambient lights), plus the light
// map, and the alpha map. A light sample counts where it is above both the
// interpolated normal and the triangle's face normal (the one horizon rule, as in
// invrender.render.image.render; lights.glsl); with SHADOWS, each light's shadow-map
// visibility multiplies it on top (shadows.glsl).
//
// `#include <name>` blocks are supplied by invrender.viewer.glsl.assemble_shader:
// <technique> the chosen technique's file, <brdf> the model's GLSL file and source,
// <model> the block generated from the model's ModelSpec (struct Params, read_params,
// brdf, diffuse_reflectance). ALPHA_MODE (0 opaque, 1 test, 2 blend), HAS_LIGHTMAP and
// SHADOWS (0 / 1: RenderSettings.shadows and the mesh) and RELIEF_SHADOW (0 / 1:
// Technique.self_shadow; the technique then defines relief_visibility, which
// lights.glsl's light_sample applies) are #defined by the viewer. The technique comes
// before lights.glsl (it uses no light). Lights are seen from the technique's point
// (Surface.p: where the eye ray meets the relief for the marching techniques).
//
// Output: premultiplied colour (alpha * L, alpha): the framebuffer composites it with
// glBlendFunc(ONE, ONE_MINUS_SRC_ALPHA), i.e. straight alpha "over" the background.
// Opaque and alpha-tested fragments have alpha 1 (coverage).

#include "common.glsl"
#include "brdf_common.glsl"
#include <brdf>
#include <model>
#include <technique>
#include "lights.glsl"

uniform sampler2D u_alpha;      // R32F, straight alpha in [0, 1]
uniform sampler2D u_lightmap;   // RGBA32F, rgb = incident diffuse light (radiance units)
uniform float u_alpha_cutoff;   // alpha test: fragments with alpha < cutoff are discarded

out vec4 frag_color;

void main() {
    set_uv_footprint();
    Frame f = surface_frame();
    vec3 v = normalize(u_eye - v_position);
    Surface s = technique(f, v);
    float alpha = 1.0;
#if ALPHA_MODE != 0
    alpha = clamp(map_texture(u_alpha, s.uv).r, 0.0, 1.0);
#if ALPHA_MODE == 1
    if (alpha < u_alpha_cutoff) {
        discard;
    }
    alpha = 1.0;
#endif
#endif
    Params prm = read_params(s.uv, f);
    ShadePoint sp = ShadePoint(s.p, s.normal, f.N, v_face_normal, v);
    vec3 radiance = shade_lights(sp, prm);
#if HAS_LIGHTMAP
    // baked light: diffuse reflectance times the light map, added to the direct light
    radiance += diffuse_reflectance(prm) * map_texture(u_lightmap, s.uv).rgb;
#endif
    frag_color = vec4(radiance * alpha, alpha);
}
