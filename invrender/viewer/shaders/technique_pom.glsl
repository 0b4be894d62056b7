// Technique "pom": parallax occlusion mapping (Tatarchuk 2006): the linear search of
// relief.glsl, then the secant through the last two layers' relief samples.
#include "relief.glsl"

Surface technique(Frame f, vec3 v) {
    return relief_surface(f, v, MARCH_POM);
}
