// Technique "parallax": parallax mapping with offset limiting (lecture notes),
// then normal mapping at the offset uv, as invrender.mapping.techniques.parallax_uv.
//
//   h_n = s * h(uv0) - b,   offset = h_n * V.xy   (V the unit view vector in tangent
//   space; offset limiting: no division by V.z)
//
// The offset is a world-space step along T and B; the fragment's surface metric P
// (interpolated from invrender.mapping.metric.vertex_uv_metric) turns it into a uv
// step: uv = uv0 + P * offset. On an axis-aligned affine layout P is
// diag(1 / |dp/du|, -1 / |dp/dv|) (B points toward decreasing v).
Surface technique(Frame f, vec3 v) {
    vec3 V = to_tangent(f, v);
    float h = textureLod(u_height, v_uv, 0.0).r;  // bilinear at level 0, as the twin
    float hn = u_height_scale * h - u_parallax_bias;
    vec2 offset = hn * V.xy;
    vec2 uv = v_uv + uv_metric() * offset;
    return Surface(uv, mapped_normal(f, uv), v_position);
}
