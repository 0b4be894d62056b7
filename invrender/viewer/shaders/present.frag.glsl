// Window presentation: box-downsample the supersampled float image by
// u_supersample and encode linear radiance as sRGB for the display.
uniform sampler2D u_image;
uniform int u_supersample;

in vec2 v_texcoord;
out vec4 frag_color;

vec3 linear_to_srgb(vec3 x) {
    x = clamp(x, 0.0, 1.0);
    return mix(12.92 * x, 1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, x));
}

void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * u_supersample;
    vec3 sum = vec3(0.0);
    for (int j = 0; j < u_supersample; ++j) {
        for (int i = 0; i < u_supersample; ++i) {
            sum += texelFetch(u_image, base + ivec2(i, j), 0).rgb;
        }
    }
    frag_color = vec4(linear_to_srgb(sum / float(u_supersample * u_supersample)), 1.0);
}
