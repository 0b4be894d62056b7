// Guards and terms shared by the BRDFs, as invrender.shading.brdf / terms (the same
// formulas and the same epsilons, in float32):
//   - a cosine that divides is clamped to COS_EPS first; every model is zero where
//     n.l <= 0 or n.v <= 0;
//   - microfacet alpha is floored at ALPHA_MIN;
//   - x^n is exp(n log(max(x, TINY))), 0 where x <= 0;
//   - angles come from atan(|a x b|, a.b).

const float PI = 3.14159265358979323846;
const float COS_EPS = 1e-6;
const float ALPHA_MIN = 1e-4;
const float TINY = 1e-12;

vec3 safe_normalize(vec3 x) {
    return x * inversesqrt(dot(x, x) + 1e-12);
}

float safe_sqrt(float x) {
    return x > TINY ? sqrt(x) : 0.0;
}

vec3 safe_sqrt(vec3 x) {
    return mix(vec3(0.0), sqrt(max(x, vec3(TINY))), greaterThan(x, vec3(TINY)));
}

float safe_pow(float x, float n) {
    return x > 0.0 ? exp(n * log(max(x, TINY))) : 0.0;
}

float angle_between(vec3 a, vec3 b) {
    vec3 c = cross(a, b);
    float s = safe_sqrt(dot(c, c));
    float d = dot(a, b);
    return (s == 0.0 && d == 0.0) ? 0.0 : atan(s, d);
}

// GGX / Trowbridge-Reitz D with the denominator (1 - c^2) + alpha^2 c^2.
float ggx_d(float cos_h, float alpha) {
    float a2 = alpha * alpha;
    float c2 = cos_h * cos_h;
    float denom = max(1.0 - c2, 0.0) + a2 * c2;
    return cos_h > 0.0 ? a2 / (PI * denom * denom) : 0.0;
}

// Smith masking for GGX in Walter et al.'s cosine form (brdf.smith_g1_ggx).
float smith_g1_ggx(float cos_w, float alpha) {
    float c = max(cos_w, COS_EPS);
    float a2 = alpha * alpha;
    float g = 2.0 * c / (c + sqrt(a2 + (1.0 - a2) * c * c));
    return cos_w > 0.0 ? g : 0.0;
}

// (1 - c)^5 with 1 - c clamped into [0, 1].
float schlick_weight(float c) {
    float m = clamp(1.0 - c, 0.0, 1.0);
    float m2 = m * m;
    return m2 * m2 * m;
}

vec3 fresnel_schlick(vec3 f0, float c) {
    return f0 + (1.0 - f0) * schlick_weight(c);
}

// Unpolarised dielectric Fresnel, relative index eta (1 under total internal reflection).
vec3 fresnel_dielectric(float c_in, vec3 eta) {
    float c = clamp(c_in, 0.0, 1.0);
    vec3 g2 = eta * eta - 1.0 + c * c;
    vec3 g = safe_sqrt(g2);
    vec3 a = (g - c) / max(g + c, vec3(TINY));
    vec3 b = (c * (g + c) - 1.0) / max(c * (g - c) + 1.0, vec3(TINY));
    vec3 f = 0.5 * a * a * (1.0 + b * b);
    return mix(vec3(1.0), f, greaterThan(g2, vec3(0.0)));
}

// Unpolarised conductor Fresnel, complex index eta + i k (per channel).
vec3 fresnel_conductor(float c_in, vec3 eta, vec3 k) {
    float c = clamp(c_in, 0.0, 1.0);
    float c2 = c * c;
    float s2 = 1.0 - c2;
    float s4 = s2 * s2;
    vec3 t1 = eta * eta - k * k - s2;
    vec3 a2pb2 = safe_sqrt(t1 * t1 + 4.0 * eta * eta * k * k);
    vec3 a = safe_sqrt(0.5 * (a2pb2 + t1));
    vec3 term1 = a2pb2 + c2;
    vec3 term2 = 2.0 * c * a;
    vec3 rs = (term1 - term2) / max(term1 + term2, vec3(TINY));
    vec3 term3 = a2pb2 * c2 + s4;
    vec3 term4 = term2 * s2;
    vec3 rp = rs * (term3 - term4) / max(term3 + term4, vec3(TINY));
    return 0.5 * (rs + rp);
}
