// The BRDF stress harness of `invrender bench stability` (invrender.bench.stress): one
// evaluation of a model's GLSL function per fragment, at the directions stored in the
// texels of u_n, u_l, u_v (and u_t for the tangent), with the parameters and constants
// as uniforms. STRESS_UNIFORMS declares those uniforms and STRESS_CALL is the call,
// both #defined by the harness from the model's ModelSpec.

#include "brdf_common.glsl"
#include <brdf>

STRESS_UNIFORMS
uniform sampler2D u_n;
uniform sampler2D u_l;
uniform sampler2D u_v;
uniform sampler2D u_t;

out vec4 frag_color;

void main() {
    ivec2 texel = ivec2(gl_FragCoord.xy);
    vec3 n = texelFetch(u_n, texel, 0).xyz;
    vec3 l = texelFetch(u_l, texel, 0).xyz;
    vec3 v = texelFetch(u_v, texel, 0).xyz;
    vec3 t = texelFetch(u_t, texel, 0).xyz;
    frag_color = vec4(STRESS_CALL, 1.0);
}
