// Mesh vertex shader: world-space attributes straight through (the mesh is stored
// in world space, so there is no model matrix), clip position from one matrix.
//
// in_tangent.xyz is dp/du, in_tangent.w the handedness sign (glTF TANGENT).
// in_uv is our uv (v down) and is used as GL's (s, t) unchanged: textures are
// uploaded row 0 first, so t = 0 is row 0 = v = 0 (see invrender/viewer/renderer.py).
// in_uv_metric is the per-vertex surface metric P (row-major 2 x 2,
// invrender.mapping.metric.vertex_uv_metric), interpolated for the parallax step.
// The mesh is drawn unindexed (three vertices per triangle), so that each vertex can
// carry its triangle's face normal (in_face_normal, the same at all three).
// u_shell > 0 draws the relief layer's top shell: the mesh moved that far along its
// vertex normals (invrender.mapping.silhouette; relief.glsl maps it back to the base).

uniform mat4 u_world_to_clip;
uniform float u_shell;          // 0: the mesh itself

in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec3 in_face_normal;
in vec4 in_uv_metric;

out vec3 v_position;
out vec3 v_normal;
out vec4 v_tangent;
out vec2 v_uv;
out vec4 v_uv_metric;
flat out vec3 v_face_normal;

void main() {
    v_position = in_position + normalize(in_normal) * u_shell;
    v_normal = in_normal;
    v_tangent = in_tangent;
    v_uv = in_uv;
    v_uv_metric = in_uv_metric;
    v_face_normal = in_face_normal;
    gl_Position = u_world_to_clip * vec4(v_position, 1.0);
}
