// Shadow-map lookups of the viewer (invrender.viewer.shadows renders the maps; layout in
// shadow_space.glsl), compiled where SHADOWS is 1. shadow_visibility(k, sp, needed) in
// [0, 1] multiplies light k's whole contribution, on top of the one horizon rule
// (lights.glsl), where the PyTorch side (invrender.render.visibility) and Mitsuba trace a
// shadow ray per light sample:
//
// - point light: the cube map from its position; directional: the orthographic map.
//   Percentage-closer filtering over SHADOW_TAPS taps of a disk of SHADOW_PCF_TEXELS
//   texels' radius (aliasing: a hard edge is blurred over about two texels).
// - rectangle / disk / sphere / box and sphere volume lights: the cube map from the
//   light's centre, with the PCF disk widened by the light's size r (its equivalent
//   radius, u_shadow_light_size), as in PCSS: a blocker search over a disk of
//   SHADOW_SEARCH r / d (d: the fragment's distance from the centre; it holds the
//   occluders between the fragment and the light from d / 2 on), then a filter of
//   angular radius r (d - d_b) / (d d_b) (d_b: the mean blocker distance; the
//   penumbra of a disk of radius r). A tap counts as a blocker only inside the cone
//   from the fragment to the emitter (shadow_blocks), so a wide filter does not shadow
//   the fragment's own curved neighbourhood. This approximates the per-sample rays:
//   one visibility per light rather than per sample (exact where the whole light is
//   visible or hidden), from a map rendered at the centre (surfaces that only parts
//   of the light see are missing from it), with blockers taken at one mean distance.
// - ambient light: not occluded here (the PyTorch side and Mitsuba do occlude the
//   environment samples: cavities come out brighter in the viewer).
//
// Each tap compares the map with the distance along its own direction to the plane of
// the fragment's triangle (ng through p: exact for a planar receiver), less a
// slope-scaled bias of
//   d * texel * (SHADOW_BIAS_CONSTANT + SHADOW_BIAS_SLOPE * min(tan theta, SHADOW_MAX_SLOPE))
// plus u_shadow_epsilon (theta: between ng and the light; texel: one texel in tangent
// units at unit distance; for orthographic maps the world size of a texel instead of
// d * texel).

#include "shadow_space.glsl"

#define SHADOW_TAPS 16
#define SHADOW_PCF_TEXELS 1.0
#define SHADOW_BIAS_CONSTANT 1.0
#define SHADOW_BIAS_SLOPE 1.0
#define SHADOW_MAX_SLOPE 10.0
#define SHADOW_MAX_SPREAD 0.5   // widest filter, in tangent units (about 27 degrees)
#define SHADOW_SEARCH 1.0      // blocker search radius, in units of the light's size / d
#define SHADOW_CONE_SLACK 0.5  // PCF taps: the emitter cone test at this share of the offset

uniform sampler2DArray u_shadow_maps;          // R32F, distances / depths
uniform int u_shadow_layer[MAX_LIGHTS];        // light k's first layer; -1: no shadow map
uniform float u_shadow_light_size[MAX_LIGHTS]; // equivalent radius (0: a point source)
uniform mat4 u_shadow_matrix[MAX_LIGHTS];      // directional: world -> (ndc x, y, depth)
uniform float u_shadow_texel;                  // 2 / N: one texel in ndc units
uniform float u_shadow_epsilon;                // constant bias (world units)

// A Vogel (golden-angle) disk of SHADOW_TAPS points, centred on its mean.
const vec2 SHADOW_DISK[SHADOW_TAPS] = vec2[SHADOW_TAPS](
    vec2(0.189936, 0.027087), vec2(-0.212612, 0.233913), vec2(0.047718, -0.366684),
    vec2(0.297731, 0.398260), vec2(-0.509063, -0.065287), vec2(0.507855, -0.287598),
    vec2(-0.152306, 0.642612), vec2(-0.302402, -0.580507), vec2(0.697802, 0.277117),
    vec2(-0.699096, 0.321096), vec2(0.356514, -0.706642), vec2(0.266890, 0.836019),
    vec2(-0.751586, -0.416099), vec2(0.910294, -0.170145), vec2(-0.534347, 0.805859),
    vec2(-0.113327, -0.949003));

// What the lookups of one fragment and light share.
struct ShadowQuery {
    bool ortho;    // an orthographic map (directional light), else a cube map
    int layer;     // first layer
    vec3 rel;      // fragment - light centre (cube) / light-space (ndc x, y, depth)
    float d;       // distance from the centre (cube) / depth (orthographic)
    vec3 dir;      // unit direction from the light (cube) / toward the light (ortho)
    vec3 a;        // tangent axes of the taps: about dir (cube), world per ndc (ortho)
    vec3 b;
    vec3 ng;       // face normal of the receiver
    float bias;
    float size;    // the light's equivalent radius (0: a point source)
};

float shadow_tan(vec3 ng, vec3 to_light) {
    float c = clamp(dot(ng, to_light), 1e-4, 1.0);
    return min(sqrt(max(1.0 - c * c, 0.0)) / c, SHADOW_MAX_SLOPE);
}

// The map's value at a tap offset (ndc for orthographic maps, tangent units about dir
// for cube maps) and the receiver plane's distance / depth there. (Both branches are
// arithmetic only and share one texture fetch: a software rasteriser runs every branch
// its lanes take.)
vec2 shadow_tap(ShadowQuery q, vec2 offset) {
    vec3 at;
    float plane;
    float spread;
    if (q.ortho) {
        at = vec3((q.rel.xy + offset) * 0.5 + 0.5, float(q.layer));
        vec3 w = offset.x * q.a + offset.y * q.b;     // the world step of the tap
        plane = q.d + dot(w, q.ng) / max(dot(q.dir, q.ng), 1e-4);
        spread = SHADOW_MAX_SLOPE * length(w);
    } else {
        vec3 t = normalize(q.dir + offset.x * q.a + offset.y * q.b);
        int f = cube_face(t);
        vec2 ndc = vec2(dot(t, CUBE_RIGHT[f]), dot(t, CUBE_UP[f])) / dot(t, CUBE_FORWARD[f]);
        at = vec3(ndc * 0.5 + 0.5, float(q.layer + f));
        float denom = dot(t, q.ng);
        plane = denom < -1e-6 ? dot(q.rel, q.ng) / denom : 1e30;
        spread = q.d * SHADOW_MAX_SLOPE * length(offset);
    }
    float stored = texture(u_shadow_maps, at).r;
    return vec2(stored, min(plane, q.d + spread));
}

// Whether the surface stored at a tap (s.x; s.y: the receiver plane's distance there)
// blocks the light. For an emitter of radius r, a surface point at distance s from the
// centre and delta (tangent units) off the fragment's direction lies on a segment from
// the fragment to the emitter only if s <= r d / (r + delta d): the fragment's own
// neighbourhood (s near d) is not taken for a blocker however wide the filter.
bool shadow_blocks(ShadowQuery q, vec2 s, float delta) {
    if (q.size > 0.0) {
        return s.x < min(q.d - q.bias, q.size * q.d / (q.size + delta * q.d));
    }
    return s.x < s.y - q.bias;
}

// Percentage-closer filtering over `taps` points of a disk of radius r (0 taps: 1). The
// cone test runs at SHADOW_CONE_SLACK of each offset: at the filter's rim the cone of a
// blocker at the mean distance d_b just reaches it, and blockers a little beyond d_b
// still count.
float shadow_pcf(ShadowQuery q, float r, int taps) {
    float lit = 0.0;
    for (int i = 0; i < taps; ++i) {
        vec2 offset = r * SHADOW_DISK[i];
        float delta = SHADOW_CONE_SLACK * length(offset);
        lit += shadow_blocks(q, shadow_tap(q, offset), delta) ? 0.0 : 1.0;
    }
    return taps > 0 ? lit / float(taps) : 1.0;
}

// Area and volume lights: the PCF radius from the mean blocker distance of `taps`
// search taps (PCSS); -1 where the search finds no blocker (fully lit).
float penumbra_radius(ShadowQuery q, float texel, int taps) {
    float search = clamp(SHADOW_SEARCH * q.size / q.d, texel, SHADOW_MAX_SPREAD);
    float sum = 0.0;
    float count = 0.0;
    for (int i = 0; i < taps; ++i) {
        vec2 offset = search * SHADOW_DISK[i];
        vec2 s = shadow_tap(q, offset);
        if (shadow_blocks(q, s, length(offset))) {
            sum += s.x;
            count += 1.0;
        }
    }
    if (count == 0.0) {
        return -1.0;
    }
    float db = max(sum / count, 1e-6);
    return q.size * max(q.d - db, 0.0) / (q.d * db);
}

// The lookup frame of light k at the fragment (arithmetic only).
ShadowQuery shadow_query(int k, ShadePoint sp) {
    ShadowQuery q;
    q.ortho = u_light_type[k] == LIGHT_DIRECTIONAL;
    q.layer = max(u_shadow_layer[k], 0);
    q.ng = sp.ng;
    float texel = u_shadow_texel;
    if (q.ortho) {
        mat4 m = u_shadow_matrix[k];
        mat4 rows = transpose(m);
        q.rel = (m * vec4(sp.p, 1.0)).xyz;
        q.d = q.rel.z;
        q.dir = u_light_axis0[k];
        q.a = rows[0].xyz / max(dot(rows[0].xyz, rows[0].xyz), 1e-30);
        q.b = rows[1].xyz / max(dot(rows[1].xyz, rows[1].xyz), 1e-30);
        q.size = 0.0;
        q.bias = texel * length(q.a) * (SHADOW_BIAS_CONSTANT + SHADOW_BIAS_SLOPE
                                        * shadow_tan(sp.ng, q.dir)) + u_shadow_epsilon;
    } else {
        q.rel = sp.p - u_light_position[k];
        q.d = max(length(q.rel), 1e-12);
        q.dir = q.rel / q.d;
        orthonormal_basis(q.dir, q.a, q.b);
        q.size = u_shadow_light_size[k];
        q.bias = q.d * texel * (SHADOW_BIAS_CONSTANT + SHADOW_BIAS_SLOPE
                                * shadow_tan(sp.ng, -q.dir)) + u_shadow_epsilon;
    }
    return q;
}

// Light k's visibility at the fragment; 1 unless `needed` (k has a map and lights the
// fragment). The lookups run in loops of `needed`-dependent length, so fragments and
// lights that need none skip them (a masked branch would not).
float shadow_visibility(int k, ShadePoint sp, bool needed) {
    ShadowQuery q = shadow_query(k, sp);
    float texel = u_shadow_texel;
    float r = SHADOW_PCF_TEXELS * texel;
    int search = needed && q.size > 0.0 ? SHADOW_TAPS : 0;
    float p = penumbra_radius(q, texel, search);
    if (search > 0) {
        r = p < 0.0 ? 0.0 : clamp(p, r, SHADOW_MAX_SPREAD);
    }
    return shadow_pcf(q, r, needed && r > 0.0 ? SHADOW_TAPS : 0);
}
