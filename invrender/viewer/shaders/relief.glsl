// Height-field ray marching in tangent space, shared by the techniques steep, pom,
// relief and relief_shadow: the arithmetic of invrender.mapping.relief, step for step.
//
//   H(uv) = s h(uv) - b             (u_height_scale, u_parallax_bias; h bilinear at level 0)
//   V = the unit view vector in tangent space, P = the fragment's surface metric
//   slope = P V.xy / max(V.z, MIN_COS),   uv(z) = uv0 + slope z
//   the relief's layer: top = s - b, bottom = -b
//   n = floor(mix(max_layers, min_layers, clamp(V.z, 0, 1)) + 0.5), at least 1
//   linear search: z_i = top - (top - bottom) i / n, i = 0..n: the first i with
//       z_i <= H(uv(z_i)) (i = n at the latest) brackets the hit by (z_{i-1}, z_i)
//       (both top where i = 0)
//   relief: refine_steps halvings of the bracket (binary search)
//   steep: z* = z_i;   pom, relief: the secant z* = z_a + w (z_b - z_a),
//       w = clamp(d_a / (d_a - d_b), 0, 1) (0 where d_a - d_b <= 1e-12), d = z - H(uv(z))
//
// The hit (uv(z*), z*) is shaded with the normal map at uv(z*) and lit from the eye
// ray's point base + v z* / max(V.z, MIN_COS) (HeightRay.position).
//
// Self-shadow (relief_visibility, used by lights.glsl's light_sample where RELIEF_SHADOW
// is 1): toward the tangent-space light direction L, m = shadow_layers samples
//   z_j = z* + (j / m)(top - z*),  uv_j = uv* + P (L.xy / max(L.z, MIN_COS)) (z_j - z*),
//   t_j = (z_j - z*) / max(L.z, MIN_COS),
//   vis = clamp(1 - k max_j (H(uv_j) - z_j) / t_j, 0, 1)     (k = shadow_sharpness),
// and vis = 1 where L.z <= 0 or z* = top (the horizon rule dims those already).
//
// Heights are read with textureLod(u_height, uv, 0): a loop has no screen derivatives.
//
// Silhouettes (invrender.mapping.silhouette): in the shell pass (u_shell = s - b > 0, the
// mesh drawn that far along its normals) the fragment's eye ray is taken back to the
// base plane, uv0 = v_uv - slope u_shell, and the fragment is discarded where the hit
// leaves the uv layout (in_chart); the base pass (u_shell = 0) then fills the rest.

uniform int u_min_layers;       // ReliefSettings.min_layers (head-on)
uniform int u_max_layers;       // ReliefSettings.max_layers (grazing)
uniform int u_refine_steps;     // ReliefSettings.refine_steps (binary-search halvings)
uniform int u_shadow_layers;    // ReliefSettings.shadow_layers (samples toward a light)
uniform float u_shadow_sharpness;  // ReliefSettings.shadow_sharpness (k)
uniform float u_shell;          // the shell pass's offset above the base (0: the base pass)
uniform sampler2D u_chart;      // R8, 1 on the texels the uv layout covers (shell pass)

const float MIN_COS = 0.05;     // invrender.mapping.relief.MIN_COS

#define MARCH_STEEP 0
#define MARCH_POM 1
#define MARCH_RELIEF 2

// The eye ray of the fragment through the relief layer (relief.HeightRay).
struct HeightRay {
    vec2 uv0;      // where the ray meets the base surface
    vec2 slope;    // uv change per unit of height
    float view_z;  // V.z (unclamped)
    float top;     // s - b
    float bottom;  // -b
};

// The hit of the latest march (relief_surface), for the self-shadow of its light samples.
HeightRay g_relief_ray;
vec2 g_relief_uv;
float g_relief_z;
Frame g_relief_frame;

float relief_height(vec2 uv) {
    return u_height_scale * textureLod(u_height, uv, 0.0).r - u_parallax_bias;
}

vec2 ray_uv(HeightRay r, float z) {
    return r.uv0 + r.slope * z;
}

HeightRay height_ray(Frame f, vec3 v) {
    vec3 V = to_tangent(f, v);
    HeightRay r;
    r.slope = uv_metric() * (V.xy / max(V.z, MIN_COS));
    r.uv0 = v_uv - r.slope * u_shell;
    r.view_z = V.z;
    r.top = u_height_scale - u_parallax_bias;
    r.bottom = -u_parallax_bias;
    return r;
}

// Layers of the linear search (relief.layer_counts).
float layer_count(float view_z) {
    float lo = float(u_min_layers);
    float hi = float(u_max_layers);
    return max(floor(hi + (lo - hi) * clamp(view_z, 0.0, 1.0) + 0.5), 1.0);
}

// The last layer above the relief and the first on or below it (relief._linear_search).
void linear_search(HeightRay r, out float z_above, out float z_below) {
    float n = layer_count(r.view_z);
    float depth = r.top - r.bottom;
    float prev = r.top;
    z_above = r.top;
    z_below = r.bottom;
    for (int i = 0; i <= u_max_layers; ++i) {
        float z = r.top - depth * float(i) / n;
        if (float(i) >= n || z <= relief_height(ray_uv(r, z))) {
            z_below = z;
            z_above = i == 0 ? z : prev;
            return;
        }
        prev = z;
    }
}

// refine_steps halvings of the bracket (relief._binary_search).
void binary_search(HeightRay r, inout float z_above, inout float z_below) {
    for (int k = 0; k < u_refine_steps; ++k) {
        float mid = 0.5 * (z_above + z_below);
        if (mid <= relief_height(ray_uv(r, mid))) {
            z_below = mid;
        } else {
            z_above = mid;
        }
    }
}

// The ray's crossing of the line through the bracket's two relief samples (relief._secant).
float secant(HeightRay r, float z_above, float z_below) {
    float d_above = z_above - relief_height(ray_uv(r, z_above));
    float d_below = z_below - relief_height(ray_uv(r, z_below));
    float denom = d_above - d_below;
    float w = denom > 1e-12 ? clamp(d_above / denom, 0.0, 1.0) : 0.0;
    return z_above + w * (z_below - z_above);
}

// The hit's height z* by MARCH_STEEP, MARCH_POM or MARCH_RELIEF (relief.march).
float relief_march(HeightRay r, int kind) {
    float z_above, z_below;
    linear_search(r, z_above, z_below);
    if (kind == MARCH_STEEP) {
        return z_below;
    }
    if (kind == MARCH_RELIEF) {
        binary_search(r, z_above, z_below);
    }
    return secant(r, z_above, z_below);
}

// Whether uv lies in [0, 1]^2 on a texel the uv layout covers (silhouette.inside_chart).
bool in_chart(vec2 uv) {
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) {
        return false;
    }
    ivec2 size = textureSize(u_chart, 0);
    ivec2 texel = min(ivec2(floor(uv * vec2(size))), size - 1);
    return texelFetch(u_chart, texel, 0).r > 0.5;
}

// A marching technique: normal mapping at the hit, lit from the eye ray's point there.
Surface relief_surface(Frame f, vec3 v, int kind) {
    HeightRay r = height_ray(f, v);
    float z = relief_march(r, kind);
    vec2 uv = ray_uv(r, z);
    if (u_shell > 0.0 && !in_chart(uv)) {
        discard;  // the shell's ray passes beside the mesh
    }
    g_relief_ray = r;
    g_relief_uv = uv;
    g_relief_z = z;
    g_relief_frame = f;
    vec3 p = v_position + v * ((z - u_shell) / max(r.view_z, MIN_COS));
    return Surface(uv, mapped_normal(f, uv), p);
}

// Soft self-shadow of the latest hit toward the unit world direction l
// (relief.relief_visibility).
float relief_visibility(vec3 l) {
    vec3 L = to_tangent(g_relief_frame, l);
    float rise_top = g_relief_ray.top - g_relief_z;
    if (!(L.z > 0.0) || !(rise_top > 0.0)) {
        return 1.0;
    }
    float lz = max(L.z, MIN_COS);
    vec2 slope = uv_metric() * (L.xy / lz);
    float worst = -1e30;
    for (int j = 1; j <= u_shadow_layers; ++j) {
        float rise = rise_top * (float(j) / float(u_shadow_layers));
        float z_j = g_relief_z + rise;
        float excess = relief_height(g_relief_uv + slope * rise) - z_j;
        worst = max(worst, excess / max(rise / lz, 1e-12));
    }
    return clamp(1.0 - u_shadow_sharpness * worst, 0.0, 1.0);
}
