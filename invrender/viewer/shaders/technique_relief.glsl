// Technique "relief": relief mapping (Policarpo, Oliveira & Comba 2005): the linear
// search of relief.glsl, refine_steps halvings of the bracket, then the secant.
#include "relief.glsl"

Surface technique(Frame f, vec3 v) {
    return relief_surface(f, v, MARCH_RELIEF);
}
