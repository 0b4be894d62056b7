// Displacement mapping, tessellation evaluation: every attribute interpolated linearly
// over the triangle (as invrender.mapping.displace.subdivide), then the point moved
// along the interpolated, normalised normal by the height (displace(keep_frame=True)):
//   p' = p + N (s h(uv) - b),   h bilinear at level 0,
// keeping the base surface's frame (normal, tangent) and metric for the shading.

layout(triangles, equal_spacing, ccw) in;

uniform mat4 u_world_to_clip;
uniform sampler2D u_height;     // R32F, height in [0, 1]
uniform float u_height_scale;   // s
uniform float u_parallax_bias;  // b

in vec3 e_position[];
in vec3 e_normal[];
in vec4 e_tangent[];
in vec2 e_uv[];
in vec4 e_uv_metric[];

out vec3 g_position;
out vec3 g_normal;
out vec4 g_tangent;
out vec2 g_uv;
out vec4 g_uv_metric;

vec3 lerp3(vec3 a, vec3 b, vec3 c) {
    return gl_TessCoord.x * a + gl_TessCoord.y * b + gl_TessCoord.z * c;
}

vec4 lerp4(vec4 a, vec4 b, vec4 c) {
    return gl_TessCoord.x * a + gl_TessCoord.y * b + gl_TessCoord.z * c;
}

void main() {
    vec3 p = lerp3(e_position[0], e_position[1], e_position[2]);
    vec3 n = lerp3(e_normal[0], e_normal[1], e_normal[2]);
    vec2 uv = gl_TessCoord.x * e_uv[0] + gl_TessCoord.y * e_uv[1] + gl_TessCoord.z * e_uv[2];
    float h = u_height_scale * textureLod(u_height, uv, 0.0).r - u_parallax_bias;
    g_position = p + n * (h * inversesqrt(max(dot(n, n), 1e-30)));
    g_normal = n;
    g_tangent = lerp4(e_tangent[0], e_tangent[1], e_tangent[2]);
    g_uv = uv;
    g_uv_metric = lerp4(e_uv_metric[0], e_uv_metric[1], e_uv_metric[2]);
    gl_Position = u_world_to_clip * vec4(g_position, 1.0);
}
