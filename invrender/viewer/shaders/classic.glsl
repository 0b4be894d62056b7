// Classic models as invrender.shading.classic: Lambert, Phong and Blinn-Phong (the
// classic OpenGL forms of the lecture notes and the energy-normalised ones), and
// Oren-Nayar (full, and qualitative). f_r, zero unless n.l > 0 and n.v > 0.

vec3 brdf_lambert(vec3 n, vec3 l, vec3 v, vec3 albedo) {
    bool front = dot(n, l) > 0.0 && dot(n, v) > 0.0;
    return front ? albedo * (1.0 / PI) : vec3(0.0);
}

// Classic:    f = k_d/pi + k_s c^n / (pi max(N.L, COS_EPS))
// Normalised: f = k_d/pi + k_s (n + 2)/(2 pi) c^n   (Phong,  c = R.V, R = 2(L.N)N - L)
//             f = k_d/pi + k_s (n + 8)/(8 pi) c^n   (Blinn,  c = N.H)
vec3 phong_family(vec3 n, vec3 l, vec3 v, vec3 albedo, vec3 specular, float shininess,
                  bool half_vector, bool normalized) {
    float cos_l = dot(n, l);
    float cos_v = dot(n, v);
    if (!(cos_l > 0.0 && cos_v > 0.0)) {
        return vec3(0.0);
    }
    vec3 f = albedo * (1.0 / PI);
    float c = half_vector ? dot(n, safe_normalize(l + v)) : 2.0 * cos_l * cos_v - dot(l, v);
    float lobe = safe_pow(min(c, 1.0), shininess);
    if (normalized) {
        float norm = half_vector ? (shininess + 8.0) / (8.0 * PI)
                                 : (shininess + 2.0) / (2.0 * PI);
        f += specular * norm * lobe;
    } else {
        f += specular * lobe / (PI * max(cos_l, COS_EPS));
    }
    return f;
}

vec3 brdf_phong(vec3 n, vec3 l, vec3 v, vec3 albedo, vec3 specular, float shininess) {
    return phong_family(n, l, v, albedo, specular, shininess, false, false);
}

vec3 brdf_phong_normalized(vec3 n, vec3 l, vec3 v, vec3 albedo, vec3 specular,
                           float shininess) {
    return phong_family(n, l, v, albedo, specular, shininess, false, true);
}

vec3 brdf_blinn_phong(vec3 n, vec3 l, vec3 v, vec3 albedo, vec3 specular, float shininess) {
    return phong_family(n, l, v, albedo, specular, shininess, true, false);
}

vec3 brdf_blinn_phong_normalized(vec3 n, vec3 l, vec3 v, vec3 albedo, vec3 specular,
                                 float shininess) {
    return phong_family(n, l, v, albedo, specular, shininess, true, true);
}

float tan_guarded(float x) {
    return sin(x) / max(cos(x), COS_EPS);
}

// The Oren-Nayar angles: alpha = max(theta_i, theta_r), beta = min(...), and
// cos(phi_r - phi_i) from the projections on the tangent plane.
void oren_nayar_angles(vec3 n, vec3 l, vec3 v, out float a, out float b, out float cos_phi) {
    float theta_i = angle_between(n, l);
    float theta_r = angle_between(n, v);
    a = max(theta_i, theta_r);
    b = min(theta_i, theta_r);
    vec3 lt = safe_normalize(l - n * dot(n, l));
    vec3 vt = safe_normalize(v - n * dot(n, v));
    cos_phi = clamp(dot(lt, vt), -1.0, 1.0);
}

vec3 brdf_oren_nayar(vec3 n, vec3 l, vec3 v, vec3 albedo, float sigma) {
    if (!(dot(n, l) > 0.0 && dot(n, v) > 0.0)) {
        return vec3(0.0);
    }
    float a, b, cos_phi;
    oren_nayar_angles(n, l, v, a, b, cos_phi);
    float s2 = sigma * sigma;
    float c1 = 1.0 - 0.5 * s2 / (s2 + 0.33);
    float k2 = 0.45 * s2 / (s2 + 0.09);
    float two_b_pi = 2.0 * b / PI;
    float c2 = cos_phi >= 0.0 ? k2 * sin(a) : k2 * (sin(a) - two_b_pi * two_b_pi * two_b_pi);
    float q = 4.0 * a * b / (PI * PI);
    float c3 = 0.125 * s2 / (s2 + 0.09) * q * q;
    float l1 = c1 + cos_phi * c2 * tan_guarded(b)
               + (1.0 - abs(cos_phi)) * c3 * tan_guarded(0.5 * (a + b));
    float l2 = 0.17 * s2 / (s2 + 0.13) * (1.0 - cos_phi * two_b_pi * two_b_pi);
    vec3 f = albedo / PI * l1 + albedo * albedo / PI * l2;
    return max(f, vec3(0.0));
}

vec3 brdf_oren_nayar_qualitative(vec3 n, vec3 l, vec3 v, vec3 albedo, float sigma) {
    if (!(dot(n, l) > 0.0 && dot(n, v) > 0.0)) {
        return vec3(0.0);
    }
    float a, b, cos_phi;
    oren_nayar_angles(n, l, v, a, b, cos_phi);
    float s2 = sigma * sigma;
    float big_a = 1.0 - 0.5 * s2 / (s2 + 0.33);
    float big_b = 0.45 * s2 / (s2 + 0.09);
    return albedo / PI * (big_a + big_b * max(cos_phi, 0.0) * sin(a) * tan_guarded(b));
}
