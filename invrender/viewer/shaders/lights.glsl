// Every light of invrender.scene.lights, as invrender.shading.lights.gather_incident
// and invrender.render.core.shade_texels:
//   L_o = sum_lights sum_j f(n, l_j, v) * E_j * max(n.l_j, 0),   n the mapped normal,
// with the one horizon rule (invrender.shading.lights.horizon_mask): sample l_j counts
// iff dot(N, l_j) > 0 and dot(ng, l_j) > 0, N the interpolated (un-mapped) normal and
// ng the triangle's face normal. There is no separate view test: the BRDF clamps
// against the mapped normal itself. The sample sets are the PyTorch side's, point for
// point: the midpoints of a k x k grid (k = u_light_grid for area and volume lights,
// u_ambient_grid for ambient light), the concentric disk map, uniform cone sampling
// with chord lengths, and cosine-weighted hemisphere samples about N.
//
// MAX_LIGHTS is #defined by the viewer; `Params` and `brdf` come from <model>,
// `diffuse_reflectance` too (the classic ambient term). Shadows (shadows.glsl) multiply
// each light's contribution on top of the horizon rule; ambient light is not occluded.
//
// One packed array of lights (invrender.viewer.glsl.pack_lights fills it):
//   type           position        color        axis0               axis1    radius
//   0 point        position        intensity    (kc, kl, kq)        -        -
//   1 directional  -               irradiance   unit to-light dir   -        -
//   2 rectangle    center          radiance     u_axis              v_axis   -
//   3 disk         center          radiance     normal (unit)       -        radius
//   4 sphere       center          radiance     -                   -        radius
//   5 box_volume   center          emission     half_size           -        -
//   6 sphere_vol.  center          emission     -                   -        radius
//   7 ambient      -               radiance     -                   -        -

#ifndef RELIEF_SHADOW
#define RELIEF_SHADOW 0
#endif

#define LIGHT_POINT 0
#define LIGHT_DIRECTIONAL 1
#define LIGHT_RECTANGLE 2
#define LIGHT_DISK 3
#define LIGHT_SPHERE 4
#define LIGHT_BOX_VOLUME 5
#define LIGHT_SPHERE_VOLUME 6
#define LIGHT_AMBIENT 7

uniform int u_num_lights;
uniform int u_light_type[MAX_LIGHTS];
uniform vec3 u_light_position[MAX_LIGHTS];
uniform vec3 u_light_color[MAX_LIGHTS];
uniform vec3 u_light_axis0[MAX_LIGHTS];
uniform vec3 u_light_axis1[MAX_LIGHTS];
uniform float u_light_radius[MAX_LIGHTS];

uniform int u_light_grid;     // k: k*k samples per area / volume light
uniform int u_ambient_grid;   // k: k*k cosine-weighted samples per ambient light
uniform int u_ambient_mode;   // 0 "classic" (L_a rho_d), 1 "environment"

// The surface point being shaded.
struct ShadePoint {
    vec3 p;    // world position
    vec3 n;    // shading normal (unit; the technique's, e.g. normal-mapped)
    vec3 ni;   // interpolated vertex normal (unit, un-mapped): the horizon, and the
               // axis of the ambient hemisphere
    vec3 ng;   // geometric (face) normal (unit): the horizon too
    vec3 v;    // unit direction toward the eye
};

// The one horizon rule (invrender.shading.lights.horizon_mask).
bool above_horizon(ShadePoint sp, vec3 l) {
    return dot(sp.ni, l) > 0.0 && dot(sp.ng, l) > 0.0;
}

// One sample: f(n, l, v) E max(n.l, 0), zero below the horizon; with RELIEF_SHADOW
// times the relief's self-shadow toward l (relief_visibility of relief.glsl, as the
// PyTorch twin's occlusion of every light sample, ambient samples included).
vec3 light_sample(ShadePoint sp, Params prm, vec3 l, vec3 e) {
    if (!above_horizon(sp, l)) {
        return vec3(0.0);
    }
    vec3 c = brdf(sp.n, l, sp.v, prm) * e * max(dot(sp.n, l), 0.0);
#if RELIEF_SHADOW
    c *= relief_visibility(l);  // (a branch around it costs more than it saves)
#endif
    return c;
}

// Midpoint (s, t) of cell (i, j) of a k x k grid on the unit square (lights.grid).
vec2 grid_point(int i, int j, int k) {
    return (vec2(float(i), float(j)) + 0.5) / float(k);
}

// Shirley & Chiu's concentric map of [0, 1]^2 to the unit disk (lights.concentric_disk).
vec2 concentric_disk(vec2 st) {
    float a = 2.0 * st.x - 1.0;
    float b = 2.0 * st.y - 1.0;
    bool use_a = abs(a) > abs(b);
    float safe_a = a == 0.0 ? 1.0 : a;
    float safe_b = b == 0.0 ? 1.0 : b;
    float r = use_a ? a : b;
    float phi = use_a ? (PI / 4.0) * (b / safe_a) : (PI / 2.0) - (PI / 4.0) * (a / safe_b);
    return vec2(r * cos(phi), r * sin(phi));
}

// (a, b) with (a, b, w) orthonormal, w unit (Duff et al. 2017; lights.orthonormal_basis).
void orthonormal_basis(vec3 w, out vec3 a, out vec3 b) {
    float sgn = w.z >= 0.0 ? 1.0 : -1.0;
    float p = -1.0 / (sgn + w.z);
    float q = w.x * w.y * p;
    a = vec3(1.0 + sgn * w.x * w.x * p, sgn * q, -sgn * w.x);
    b = vec3(q, sgn + w.y * w.y * p, -w.y);
}

// The cone from x around the sphere (center, radius) (lights._cone): its axis w, the
// basis (a, b), cos theta_max (-1 from inside: every direction) and solid angle.
struct Cone {
    vec3 w;
    vec3 a;
    vec3 b;
    float cos_max;
    float omega;
};

Cone light_cone(vec3 x, vec3 center, float radius) {
    Cone c;
    vec3 oc = center - x;
    float d2 = max(dot(oc, oc), 1e-12);
    c.w = oc * inversesqrt(d2);
    float sin2 = (radius * radius) / d2;
    c.cos_max = sin2 < 1.0 ? sqrt(max(1.0 - sin2, 0.0)) : -1.0;
    orthonormal_basis(c.w, c.a, c.b);
    c.omega = 2.0 * PI * (1.0 - c.cos_max);
    return c;
}

// Direction of grid cell (s, t) in the cone: uniform in solid angle.
vec3 cone_direction(Cone c, vec2 st) {
    float cos_t = 1.0 - st.x * (1.0 - c.cos_max);
    float sin_t = sqrt(max(1.0 - cos_t * cos_t, 0.0));
    float phi = 2.0 * PI * st.y;
    return (sin_t * cos(phi)) * c.a + (sin_t * sin(phi)) * c.b + cos_t * c.w;
}

// Length of the ray x + t l (t >= 0) inside a sphere (lights.sphere_chord).
float sphere_chord(vec3 x, vec3 l, vec3 center, float radius) {
    vec3 oc = center - x;
    float b = dot(oc, l);
    float disc = b * b - (dot(oc, oc) - radius * radius);
    float root = sqrt(max(disc, 0.0));
    float t0 = max(b - root, 0.0);
    float t1 = b + root;
    return disc > 0.0 ? max(t1 - t0, 0.0) : 0.0;
}

// Length of the ray x + t l (t >= 0) inside the box center +- half (lights.box_chord).
float box_chord(vec3 x, vec3 l, vec3 center, vec3 half_size) {
    vec3 safe = mix(l, vec3(1e-12), lessThan(abs(l), vec3(1e-12)));
    vec3 inv = 1.0 / safe;
    vec3 ta = (center - half_size - x) * inv;
    vec3 tb = (center + half_size - x) * inv;
    vec3 lo = min(ta, tb);
    vec3 hi = max(ta, tb);
    float t0 = max(max(max(lo.x, lo.y), lo.z), 0.0);
    float t1 = min(min(hi.x, hi.y), hi.z);
    return max(t1 - t0, 0.0);
}

// -- one function per light type

// Point: E = I / (kc + kl d + kq d^2).
vec3 shade_point(int k, ShadePoint sp, Params prm) {
    vec3 to_light = u_light_position[k] - sp.p;
    float d2 = max(dot(to_light, to_light), 1e-12);
    vec3 l = to_light * inversesqrt(d2);
    vec3 att = u_light_axis0[k];  // (kc, kl, kq)
    float falloff = 1.0 / max(att.x + att.y * sqrt(d2) + att.z * d2, 1e-12);
    return light_sample(sp, prm, l, u_light_color[k] * falloff);
}

// Directional: l = -direction / |direction| (uploaded normalised), E = irradiance.
vec3 shade_directional(int k, ShadePoint sp, Params prm) {
    return light_sample(sp, prm, u_light_axis0[k], u_light_color[k]);
}

// Area sampling of a one-sided emitter: E_j = L_e cos(theta_y) A / (S d_j^2).
vec3 area_sample(ShadePoint sp, Params prm, vec3 y, vec3 normal, float area_per_sample,
                 vec3 radiance) {
    vec3 d = y - sp.p;
    float d2 = max(dot(d, d), 1e-12);
    vec3 l = d * inversesqrt(d2);
    float cos_y = max(-dot(l, normal), 0.0);
    return light_sample(sp, prm, l, radiance * (cos_y * area_per_sample / d2));
}

// Rectangle center + s' u_axis + t' v_axis, s', t' in [-1, 1] (grid midpoints).
vec3 shade_rectangle(int k, ShadePoint sp, Params prm) {
    vec3 c = u_light_position[k];
    vec3 u = u_light_axis0[k];
    vec3 w = u_light_axis1[k];
    vec3 nrm = cross(u, w);
    float len = length(nrm);
    vec3 normal = nrm / len;
    int g = u_light_grid;
    float per = 4.0 * len / float(g * g);
    vec3 sum = vec3(0.0);
    for (int i = 0; i < g; ++i) {
        for (int j = 0; j < g; ++j) {
            vec2 st = grid_point(i, j, g);
            vec3 y = c + (2.0 * st.x - 1.0) * u + (2.0 * st.y - 1.0) * w;
            sum += area_sample(sp, prm, y, normal, per, u_light_color[k]);
        }
    }
    return sum;
}

// Disk: the grid through the concentric map, on the basis of its normal.
vec3 shade_disk(int k, ShadePoint sp, Params prm) {
    vec3 normal = u_light_axis0[k];
    float radius = u_light_radius[k];
    vec3 a, b;
    orthonormal_basis(normal, a, b);
    int g = u_light_grid;
    float per = PI * radius * radius / float(g * g);
    vec3 sum = vec3(0.0);
    for (int i = 0; i < g; ++i) {
        for (int j = 0; j < g; ++j) {
            vec2 dxy = concentric_disk(grid_point(i, j, g));
            vec3 y = u_light_position[k] + radius * (dxy.x * a + dxy.y * b);
            sum += area_sample(sp, prm, y, normal, per, u_light_color[k]);
        }
    }
    return sum;
}

// Sphere: directions uniform in the cone it subtends, E_j = L_e Omega / S (0 inside).
vec3 shade_sphere(int k, ShadePoint sp, Params prm) {
    vec3 c = u_light_position[k];
    float radius = u_light_radius[k];
    vec3 oc = c - sp.p;
    if (!(dot(oc, oc) > radius * radius)) {
        return vec3(0.0);
    }
    Cone cone = light_cone(sp.p, c, radius);
    int g = u_light_grid;
    vec3 e = u_light_color[k] * (cone.omega / float(g * g));
    vec3 sum = vec3(0.0);
    for (int i = 0; i < g; ++i) {
        for (int j = 0; j < g; ++j) {
            sum += light_sample(sp, prm, cone_direction(cone, grid_point(i, j, g)), e);
        }
    }
    return sum;
}

// Volumes (optically thin, uniform emission): the cone of the bounding sphere,
// E_j = emission * chord(x, l_j) * Omega / S.
vec3 shade_volume(int k, ShadePoint sp, Params prm, bool box) {
    vec3 c = u_light_position[k];
    vec3 half_size = u_light_axis0[k];
    float bound = box ? length(half_size) : u_light_radius[k];
    Cone cone = light_cone(sp.p, c, bound);
    int g = u_light_grid;
    vec3 e = u_light_color[k] * (cone.omega / float(g * g));
    vec3 sum = vec3(0.0);
    for (int i = 0; i < g; ++i) {
        for (int j = 0; j < g; ++j) {
            vec3 l = cone_direction(cone, grid_point(i, j, g));
            float chord = box ? box_chord(sp.p, l, c, half_size)
                              : sphere_chord(sp.p, l, c, bound);
            sum += light_sample(sp, prm, l, e * chord);
        }
    }
    return sum;
}

// Ambient: "classic" L_a rho_d where the eye is above N (invrender.render.image);
// "environment" a uniform environment of radiance L_a as cosine-weighted samples about
// N, E_j = pi L_a / (S max(N.l_j, 1e-4)) (lights.ambient_incident).
vec3 shade_ambient(int k, ShadePoint sp, Params prm) {
    vec3 radiance = u_light_color[k];
    if (u_ambient_mode == 0) {
        return dot(sp.ni, sp.v) > 0.0 ? diffuse_reflectance(prm) * radiance : vec3(0.0);
    }
    vec3 a, b;
    orthonormal_basis(sp.ni, a, b);
    int g = u_ambient_grid;
    float per = PI / float(g * g);
    vec3 sum = vec3(0.0);
    for (int i = 0; i < g; ++i) {
        for (int j = 0; j < g; ++j) {
            vec2 dxy = concentric_disk(grid_point(i, j, g));
            float dz = sqrt(max(1.0 - dxy.x * dxy.x - dxy.y * dxy.y, 1e-8));
            vec3 l = dxy.x * a + dxy.y * b + dz * sp.ni;
            sum += light_sample(sp, prm, l, radiance * (per / max(dz, 1e-4)));
        }
    }
    return sum;
}

#if SHADOWS
#include "shadows.glsl"
#endif

// Light k's contribution, before shadows.
vec3 shade_light(int k, ShadePoint sp, Params prm) {
    int type = u_light_type[k];
    vec3 c = vec3(0.0);
    if (type == LIGHT_POINT) {
        c = shade_point(k, sp, prm);
    } else if (type == LIGHT_DIRECTIONAL) {
        c = shade_directional(k, sp, prm);
    } else if (type == LIGHT_RECTANGLE) {
        c = shade_rectangle(k, sp, prm);
    } else if (type == LIGHT_DISK) {
        c = shade_disk(k, sp, prm);
    } else if (type == LIGHT_SPHERE) {
        c = shade_sphere(k, sp, prm);
    } else if (type == LIGHT_BOX_VOLUME) {
        c = shade_volume(k, sp, prm, true);
    } else if (type == LIGHT_SPHERE_VOLUME) {
        c = shade_volume(k, sp, prm, false);
    } else if (type == LIGHT_AMBIENT) {
        c = shade_ambient(k, sp, prm);
    }
    return c;
}

// Every light of the packed array. With SHADOWS (#defined 1 by the viewer where
// RenderSettings.shadows asks for them), a light with a shadow map (shadows.glsl) is
// multiplied by its visibility, looked up only where it contributes.
vec3 shade_lights(ShadePoint sp, Params prm) {
    vec3 radiance = vec3(0.0);
    for (int k = 0; k < u_num_lights; ++k) {
        vec3 c = shade_light(k, sp, prm);
#if SHADOWS
        bool needed = u_shadow_layer[k] >= 0 && any(greaterThan(c, vec3(0.0)));
        c *= shadow_visibility(k, sp, needed);
#endif
        radiance += c;
    }
    return radiance;
}
