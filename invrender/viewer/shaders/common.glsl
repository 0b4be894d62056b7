// Inputs shared by every technique: interpolated surface data, the geometry maps
// (height, normal) and the camera uniforms, and the per-fragment tangent frame. The
// model's parameter maps are declared by the generated <model> block
// (invrender.viewer.glsl.model_glsl).

in vec3 v_position;
in vec3 v_normal;
in vec4 v_tangent;
in vec2 v_uv;
in vec4 v_uv_metric;            // surface metric P, row-major (P00, P01, P10, P11):
                                // (du, dv) = P (a, b) for a surface step a T + b B
flat in vec3 v_face_normal;     // unit face normal, oriented like the vertex normals

uniform sampler2D u_height;     // R32F, height in [0, 1]
uniform sampler2D u_normal;     // RGBA32F, xyz = unit tangent-space normal (not encoded);
                                // with NORMAL_BC5: RG = 0.5 * xy + 0.5 (BC5), z rebuilt

uniform vec3 u_eye;             // camera position (world)
uniform float u_height_scale;   // world units of height 1
uniform float u_parallax_bias;  // lecture notes' b in h_n = s*h - b (0: base mesh = height 0)

// What a technique decides for a fragment: where to read the maps, the shading
// normal, and where it is lit from.
struct Surface {
    vec2 uv;
    vec3 normal;   // world-space unit shading normal
    vec3 p;        // world point the lights are seen from: v_position, or where the eye
                   // ray meets the relief (relief.glsl)
};

// Screen-space derivatives of the interpolated uv, set by main() before the technique:
// every map is filtered over the base uv's footprint at the technique's uv, as the
// PyTorch twin does (invrender.render.image: the G-buffer's uv_grad at the hit's uv);
// the derivatives of a marched uv jump at layer and occlusion steps.
vec2 g_uv_dx;
vec2 g_uv_dy;

void set_uv_footprint() {
    g_uv_dx = dFdx(v_uv);
    g_uv_dy = dFdy(v_uv);
}

// A map's filtered value at uv over the base uv's footprint.
vec4 map_texture(sampler2D s, vec2 uv) {
    return textureGrad(s, uv, g_uv_dx, g_uv_dy);
}

// x / |x|, finite at x = 0 (invrender.shading.brdf.safe_normalize).
vec3 unit_or_zero(vec3 x) {
    return x * inversesqrt(dot(x, x) + 1e-12);
}

// Orthonormal frame at the fragment: N the interpolated normal, T = dp/du made
// orthogonal to N, B = w * cross(N, T) (toward decreasing v, the map's +Y), as
// invrender.mapping.frame.surface_frame.
struct Frame {
    vec3 T;
    vec3 B;
    vec3 N;
};

Frame surface_frame() {
    Frame f;
    f.N = unit_or_zero(v_normal);
    vec3 t = v_tangent.xyz - f.N * dot(f.N, v_tangent.xyz);
    f.T = unit_or_zero(t);
    float w = v_tangent.w < 0.0 ? -1.0 : 1.0;
    f.B = w * cross(f.N, f.T);
    return f;
}

// World direction → tangent space (x along T, y along B, z along N).
vec3 to_tangent(Frame f, vec3 d) {
    return vec3(dot(d, f.T), dot(d, f.B), dot(d, f.N));
}

// The surface metric P of the fragment (technique_parallax.glsl).
mat2 uv_metric() {
    return mat2(v_uv_metric.x, v_uv_metric.z,    // column 0: (P00, P10)
                v_uv_metric.y, v_uv_metric.w);   // column 1: (P01, P11)
}

// Normal mapping: the map's unit normal at uv in world space
// (invrender.mapping.frame.perturb_normal; the filtered value is renormalised).
vec3 mapped_normal(Frame f, vec2 uv) {
#ifdef NORMAL_BC5
    vec2 xy = 2.0 * map_texture(u_normal, uv).rg - 1.0;
    vec3 n = unit_or_zero(vec3(xy, sqrt(max(1.0 - dot(xy, xy), 0.0))));
#else
    vec3 n = unit_or_zero(map_texture(u_normal, uv).xyz);
#endif
    return unit_or_zero(f.T * n.x + f.B * n.y + f.N * n.z);
}
