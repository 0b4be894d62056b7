// Shadow pass, vertex stage: world positions straight through (the mesh is stored in
// world space); shadow.geom.glsl projects them into each face of the light's map.

in vec3 in_position;

out vec3 v_world;

void main() {
    v_world = in_position;
    gl_Position = vec4(in_position, 1.0);
}
