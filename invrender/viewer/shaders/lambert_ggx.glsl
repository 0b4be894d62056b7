// lambert_ggx, exactly as invrender.shading.brdf.lambert_ggx (same guards):
//   f = (1 - k_s) * albedo / pi + k_s * D(h) G1(l) G1(v) / (4 |n.l| |n.v|)
// GGX D, separable Smith-GGX G1, alpha = roughness^2 (floor ALPHA_MIN), Fresnel 1,
// zero unless n.l > 0 and n.v > 0.

vec3 brdf_lambert_ggx(vec3 n, vec3 l, vec3 v, vec3 albedo, float roughness, float k_s) {
    float cos_l = dot(n, l);
    float cos_v = dot(n, v);
    if (!(cos_l > 0.0 && cos_v > 0.0)) {
        return vec3(0.0);
    }
    vec3 f = albedo * ((1.0 - k_s) / PI);
    if (k_s != 0.0) {
        float alpha = max(roughness * roughness, ALPHA_MIN);
        vec3 h = safe_normalize(l + v);
        float spec = ggx_d(dot(n, h), alpha) * smith_g1_ggx(cos_l, alpha)
                     * smith_g1_ggx(cos_v, alpha)
                     / (4.0 * max(cos_l, COS_EPS) * max(cos_v, COS_EPS));
        f += k_s * spec;
    }
    return f;
}
