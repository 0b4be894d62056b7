// Technique "normal": normal mapping, n = T n.x + B n.y + N n.z at the interpolated uv.
Surface technique(Frame f, vec3 v) {
    return Surface(v_uv, mapped_normal(f, v_uv), v_position);
}
