// Shadow pass, geometry stage: each triangle goes to the layers of one light's map
// (layered rendering, gl_Layer): the six faces of a cube map (skipping faces whose
// frustum it misses), or the one layer of an orthographic map (shadow_space.glsl).

#include "shadow_space.glsl"

layout(triangles) in;
layout(triangle_strip, max_vertices = 18) out;

in vec3 v_world[];

out vec3 g_rel;     // position relative to the light (cube maps)
out float g_depth;  // depth below the bounding sphere's light-side plane (orthographic)

uniform int u_first_layer;    // the light's first layer in the texture array
uniform int u_ortho;          // 1: orthographic map (directional light), 0: cube map
uniform vec3 u_light;         // the light's centre (cube maps)
uniform vec2 u_near_far;      // cube maps' clip planes
uniform mat4 u_ortho_matrix;  // world -> (x ndc, y ndc, depth, 1)
uniform float u_depth_range;  // orthographic depths lie in [0, u_depth_range]

void emit_ortho() {
    for (int i = 0; i < 3; ++i) {
        vec4 q = u_ortho_matrix * vec4(v_world[i], 1.0);
        gl_Layer = u_first_layer;
        g_rel = vec3(0.0);
        g_depth = q.z;
        gl_Position = vec4(q.xy, 2.0 * q.z / u_depth_range - 1.0, 1.0);
        EmitVertex();
    }
    EndPrimitive();
}

// True when all three clip positions lie outside one plane of the face's frustum.
bool outside(vec4 c[3]) {
    for (int axis = 0; axis < 2; ++axis) {
        if (c[0][axis] > c[0].w && c[1][axis] > c[1].w && c[2][axis] > c[2].w) {
            return true;
        }
        if (c[0][axis] < -c[0].w && c[1][axis] < -c[1].w && c[2][axis] < -c[2].w) {
            return true;
        }
    }
    return c[0].w < u_near_far.x && c[1].w < u_near_far.x && c[2].w < u_near_far.x;
}

void main() {
    if (u_ortho != 0) {
        emit_ortho();
        return;
    }
    vec3 rel[3] = vec3[3](v_world[0] - u_light, v_world[1] - u_light, v_world[2] - u_light);
    for (int f = 0; f < 6; ++f) {
        vec4 c[3] = vec4[3](cube_clip(rel[0], f, u_near_far), cube_clip(rel[1], f, u_near_far),
                            cube_clip(rel[2], f, u_near_far));
        if (outside(c)) {
            continue;
        }
        for (int i = 0; i < 3; ++i) {
            gl_Layer = u_first_layer + f;
            g_rel = rel[i];
            g_depth = 0.0;
            gl_Position = c[i];
            EmitVertex();
        }
        EndPrimitive();
    }
}
