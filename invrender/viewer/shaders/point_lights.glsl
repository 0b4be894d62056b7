// Point lights as invrender.shading.shade.shade_point_lights:
//   L_o = sum_k f(n, l_k, v) * I_k / (kc + kl d + kq d^2) * max(n.l_k, 0),
// dark where l_k or v is below the interpolated (geometric) normal ng.
// MAX_LIGHTS is #defined by the runtime; `Params` and `brdf` come from <model>.

uniform int u_num_lights;
uniform vec3 u_light_position[MAX_LIGHTS];
uniform vec3 u_light_intensity[MAX_LIGHTS];
uniform vec3 u_light_attenuation[MAX_LIGHTS];  // (kc, kl, kq)

vec3 shade_point_lights(vec3 p, vec3 n, vec3 ng, vec3 v, Params prm) {
    vec3 radiance = vec3(0.0);
    bool view_above = dot(ng, v) > 0.0;
    for (int k = 0; k < u_num_lights; ++k) {
        vec3 to_light = u_light_position[k] - p;
        float d2 = max(dot(to_light, to_light), 1e-12);
        vec3 l = to_light * inversesqrt(d2);
        vec3 att = u_light_attenuation[k];
        float falloff = 1.0 / max(att.x + att.y * sqrt(d2) + att.z * d2, 1e-12);
        if (view_above && dot(ng, l) > 0.0) {
            radiance += brdf(n, l, v, prm) * u_light_intensity[k] * falloff
                        * max(dot(n, l), 0.0);
        }
    }
    return radiance;
}
