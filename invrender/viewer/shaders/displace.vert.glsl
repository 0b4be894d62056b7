// Displacement mapping, vertex stage: the (pre-subdivided, undisplaced) mesh's
// attributes straight through to the tessellation control stage.

in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec4 in_uv_metric;

out vec3 c_position;
out vec3 c_normal;
out vec4 c_tangent;
out vec2 c_uv;
out vec4 c_uv_metric;

void main() {
    c_position = in_position;
    c_normal = in_normal;
    c_tangent = in_tangent;
    c_uv = in_uv;
    c_uv_metric = in_uv_metric;
}
