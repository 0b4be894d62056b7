// Shadow pass, fragment stage: the distance from the light (cube maps) or the depth
// (orthographic maps) into the R32F layer. There is no depth buffer: the layers are
// cleared to a huge distance and blended with glBlendEquation(GL_MIN), so each texel
// keeps the nearest surface.

in vec3 g_rel;
in float g_depth;

uniform int u_ortho;

out float o_distance;

void main() {
    o_distance = u_ortho != 0 ? g_depth : length(g_rel);
}
