// Technique "relief_shadow": relief mapping, with every light sample dimmed by the
// relief's soft self-shadow from the hit (relief.glsl's relief_visibility, applied by
// lights.glsl's light_sample: the viewer #defines RELIEF_SHADOW 1 for this technique,
// from Technique.self_shadow).
#include "relief.glsl"

Surface technique(Frame f, vec3 v) {
    return relief_surface(f, v, MARCH_RELIEF);
}
