// The layout of the shadow maps, shared by the pass that renders them
// (shadow.geom.glsl) and the lookups that read them (shadows.glsl).
//
// All maps live in one R32F 2D texture array (invrender.viewer.shadows.ShadowMaps):
// - a cube map (point, area and volume lights, from the light's centre) takes six
//   consecutive layers, face f = first_layer + f. Face f looks along CUBE_FORWARD[f]
//   with a 90 degree field of view: a direction d from the light lands on the face of
//   its major axis (cube_face) at ndc (dot(d, CUBE_RIGHT[f]), dot(d, CUBE_UP[f])) /
//   dot(d, CUBE_FORWARD[f]); each texel holds the distance from the light to the
//   nearest surface in that direction;
// - an orthographic map (directional lights) takes one layer: ndc
//   (x, y) = (M p).xy over the mesh's bounding sphere, each texel holding the depth
//   (M p).z from the sphere's light-side tangent plane (M: u_shadow_matrix /
//   u_ortho_matrix, invrender.viewer.shadows.ortho_matrix).
// Texture coordinates are ndc * 0.5 + 0.5 on both sides (the pass renders ndc y = -1
// into row 0, the lookups read row 0 at t = 0): no flip.

const vec3 CUBE_FORWARD[6] = vec3[6](vec3(1.0, 0.0, 0.0), vec3(-1.0, 0.0, 0.0),
                                     vec3(0.0, 1.0, 0.0), vec3(0.0, -1.0, 0.0),
                                     vec3(0.0, 0.0, 1.0), vec3(0.0, 0.0, -1.0));
const vec3 CUBE_RIGHT[6] = vec3[6](vec3(0.0, 0.0, -1.0), vec3(0.0, 0.0, 1.0),
                                   vec3(1.0, 0.0, 0.0), vec3(1.0, 0.0, 0.0),
                                   vec3(1.0, 0.0, 0.0), vec3(-1.0, 0.0, 0.0));
const vec3 CUBE_UP[6] = vec3[6](vec3(0.0, 1.0, 0.0), vec3(0.0, 1.0, 0.0),
                                vec3(0.0, 0.0, -1.0), vec3(0.0, 0.0, 1.0),
                                vec3(0.0, 1.0, 0.0), vec3(0.0, 1.0, 0.0));

// The cube face that direction d (from the light, any length) falls on.
int cube_face(vec3 d) {
    vec3 a = abs(d);
    if (a.x >= a.y && a.x >= a.z) {
        return d.x >= 0.0 ? 0 : 1;
    }
    if (a.y >= a.z) {
        return d.y >= 0.0 ? 2 : 3;
    }
    return d.z >= 0.0 ? 4 : 5;
}

// The point at rel (relative to the light) in face f's clip space: a 90 degree
// perspective with clip planes near_far (x: near, y: far).
vec4 cube_clip(vec3 rel, int f, vec2 near_far) {
    float z = dot(rel, CUBE_FORWARD[f]);
    float n = near_far.x;
    float fa = near_far.y;
    return vec4(dot(rel, CUBE_RIGHT[f]), dot(rel, CUBE_UP[f]),
                (z * (fa + n) - 2.0 * fa * n) / (fa - n), z);
}
