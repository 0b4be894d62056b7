// Displacement mapping, tessellation control: each edge is cut into as many segments
// as it spans height-map texels over ReliefSettings.texels_per_edge,
//   level = clamp(ceil(max(|du| W, |dv| H) / texels_per_edge), 1, MAX_TESS_LEVEL),
// (the span measure of invrender.mapping.displace.subdivision_levels), the inside
// level the largest of the three. An edge's level depends only on its two uvs, so the
// two triangles sharing it cut it alike (no cracks). MAX_TESS_LEVEL is #defined by the
// viewer, which pre-subdivides the mesh so that no edge needs more.

layout(vertices = 3) out;

uniform vec2 u_height_texels;     // (W, H) of the height map
uniform float u_texels_per_edge;  // ReliefSettings.texels_per_edge

in vec3 c_position[];
in vec3 c_normal[];
in vec4 c_tangent[];
in vec2 c_uv[];
in vec4 c_uv_metric[];

out vec3 e_position[];
out vec3 e_normal[];
out vec4 e_tangent[];
out vec2 e_uv[];
out vec4 e_uv_metric[];

float edge_level(vec2 a, vec2 b) {
    vec2 span = abs(a - b) * u_height_texels;
    return clamp(ceil(max(span.x, span.y) / u_texels_per_edge), 1.0, float(MAX_TESS_LEVEL));
}

void main() {
    e_position[gl_InvocationID] = c_position[gl_InvocationID];
    e_normal[gl_InvocationID] = c_normal[gl_InvocationID];
    e_tangent[gl_InvocationID] = c_tangent[gl_InvocationID];
    e_uv[gl_InvocationID] = c_uv[gl_InvocationID];
    e_uv_metric[gl_InvocationID] = c_uv_metric[gl_InvocationID];
    if (gl_InvocationID == 0) {
        // outer level k: the edge opposite vertex k
        float l0 = edge_level(c_uv[1], c_uv[2]);
        float l1 = edge_level(c_uv[2], c_uv[0]);
        float l2 = edge_level(c_uv[0], c_uv[1]);
        gl_TessLevelOuter[0] = l0;
        gl_TessLevelOuter[1] = l1;
        gl_TessLevelOuter[2] = l2;
        gl_TessLevelInner[0] = max(max(l0, l1), l2);
    }
}
