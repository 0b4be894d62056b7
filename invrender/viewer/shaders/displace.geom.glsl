// Displacement mapping, geometry stage: each displaced triangle's face normal for the
// horizon rule, unit and oriented like the sum of its vertex normals (as
// invrender.scene.mesh.face_normals of the displaced triangles), then the attributes
// mesh.frag.glsl reads (the same as mesh.vert.glsl's).

layout(triangles) in;
layout(triangle_strip, max_vertices = 3) out;

in vec3 g_position[];
in vec3 g_normal[];
in vec4 g_tangent[];
in vec2 g_uv[];
in vec4 g_uv_metric[];

out vec3 v_position;
out vec3 v_normal;
out vec4 v_tangent;
out vec2 v_uv;
out vec4 v_uv_metric;
flat out vec3 v_face_normal;

void main() {
    vec3 fn = cross(g_position[1] - g_position[0], g_position[2] - g_position[0]);
    fn /= max(length(fn), 1e-30);
    if (dot(fn, g_normal[0] + g_normal[1] + g_normal[2]) < 0.0) {
        fn = -fn;
    }
    for (int i = 0; i < 3; ++i) {
        v_position = g_position[i];
        v_normal = g_normal[i];
        v_tangent = g_tangent[i];
        v_uv = g_uv[i];
        v_uv_metric = g_uv_metric[i];
        v_face_normal = fn;
        gl_Position = gl_in[i].gl_Position;
        EmitVertex();
    }
    EndPrimitive();
}
