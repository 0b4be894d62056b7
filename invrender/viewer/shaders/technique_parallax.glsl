// Technique "parallax": parallax mapping with offset limiting (lecture notes),
// then normal mapping at the offset uv.
//
//   h_n = s * h(uv0) - b,   offset = h_n * V.xy   (V the unit view vector in tangent
//   space; offset limiting: no division by V.z)
//
// The offset is a world-space length along T and B; it becomes a uv step by
// dividing by |dp/du|, |dp/dv|, and the tangent-space +Y (B) points toward
// decreasing v, so du = +offset.x / |dp/du|, dv = -offset.y / |dp/dv|.
Surface technique(Frame f, vec3 v) {
    vec3 V = to_tangent(f, v);
    float h = texture(u_height, v_uv).r;
    float hn = u_height_scale * h - u_parallax_bias;
    vec2 offset = hn * V.xy;
    vec2 uv = v_uv + vec2(offset.x / u_uv_scale.x, -offset.y / u_uv_scale.y);
    return Surface(uv, mapped_normal(f, uv));
}
