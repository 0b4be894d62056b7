// Technique "none": the interpolated normal, maps read at the interpolated uv.
Surface technique(Frame f, vec3 v) {
    return Surface(v_uv, f.N, v_position);
}
