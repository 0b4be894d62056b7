// Inputs shared by every technique: interpolated surface data, the geometry maps
// (height, normal) and the camera uniforms, and the per-fragment tangent frame. The
// model's parameter maps are declared by the generated <model> block (runtime.py).

in vec3 v_position;
in vec3 v_normal;
in vec4 v_tangent;
in vec2 v_uv;
flat in vec3 v_face_normal;     // unit face normal, oriented like the vertex normals

uniform sampler2D u_height;     // R32F, height in [0, 1]
uniform sampler2D u_normal;     // RGBA32F, xyz = unit tangent-space normal (not encoded)

uniform vec3 u_eye;             // camera position (world)
uniform float u_height_scale;   // world units of height 1
uniform vec2 u_uv_scale;        // (|dp/du|, |dp/dv|): world length of a unit uv step
uniform float u_parallax_bias;  // lecture notes' b in h_n = s*h - b (0: base mesh = height 0)

// What a technique decides for a fragment: where to read the maps, and the
// shading normal.
struct Surface {
    vec2 uv;
    vec3 normal;   // world-space unit shading normal
};

// Orthonormal frame at the fragment: N the interpolated normal, T = dp/du made
// orthogonal to N, B = w * cross(N, T) (toward decreasing v, the map's +Y).
struct Frame {
    vec3 T;
    vec3 B;
    vec3 N;
};

Frame surface_frame() {
    Frame f;
    f.N = normalize(v_normal);
    vec3 t = v_tangent.xyz - f.N * dot(f.N, v_tangent.xyz);
    f.T = normalize(t);
    float w = v_tangent.w < 0.0 ? -1.0 : 1.0;
    f.B = w * cross(f.N, f.T);
    return f;
}

// World direction → tangent space (x along T, y along B, z along N).
vec3 to_tangent(Frame f, vec3 d) {
    return vec3(dot(d, f.T), dot(d, f.B), dot(d, f.N));
}

// Normal mapping: the map's unit normal at uv in world space.
vec3 mapped_normal(Frame f, vec2 uv) {
    vec3 n = normalize(texture(u_normal, uv).xyz);
    return normalize(f.T * n.x + f.B * n.y + f.N * n.z);
}
