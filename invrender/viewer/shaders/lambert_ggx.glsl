// lambert_ggx, exactly as invrender.shading.brdf.lambert_ggx (same guards):
//   f = (1 - k_s) * albedo / pi + k_s * D(h) G1(l) G1(v) / (4 |n.l| |n.v|)
// GGX D, separable Smith-GGX G1, alpha = roughness^2 (floor ALPHA_MIN), Fresnel 1,
// zero unless n.l > 0 and n.v > 0.

const float PI = 3.14159265358979323846;
const float COS_EPS = 1e-6;
const float ALPHA_MIN = 1e-4;

uniform float u_k_s;

float ggx_d(float cos_h, float alpha) {
    float a2 = alpha * alpha;
    float denom = cos_h * cos_h * (a2 - 1.0) + 1.0;
    return cos_h > 0.0 ? a2 / (PI * denom * denom) : 0.0;
}

float smith_g1_ggx(float cos_w, float alpha) {
    float c = max(cos_w, COS_EPS);
    float a2 = alpha * alpha;
    float g = 2.0 * c / (c + sqrt(a2 + (1.0 - a2) * c * c));
    return cos_w > 0.0 ? g : 0.0;
}

vec3 brdf(vec3 n, vec3 l, vec3 v, vec3 albedo, float roughness) {
    float cos_l = dot(n, l);
    float cos_v = dot(n, v);
    if (!(cos_l > 0.0 && cos_v > 0.0)) {
        return vec3(0.0);
    }
    vec3 f = albedo * ((1.0 - u_k_s) / PI);
    if (u_k_s != 0.0) {
        float alpha = max(roughness * roughness, ALPHA_MIN);
        vec3 hv = l + v;
        vec3 h = hv * inversesqrt(dot(hv, hv) + 1e-12);
        float spec = ggx_d(dot(n, h), alpha) * smith_g1_ggx(cos_l, alpha)
                     * smith_g1_ggx(cos_v, alpha)
                     / (4.0 * max(cos_l, COS_EPS) * max(cos_v, COS_EPS));
        f += u_k_s * spec;
    }
    return f;
}
