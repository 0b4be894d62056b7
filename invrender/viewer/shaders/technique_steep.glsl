// Technique "steep": steep parallax mapping (Kaneko et al. 2001; McGuire & McGuire
// 2005): the linear search of relief.glsl, the first layer on or below the relief.
#include "relief.glsl"

Surface technique(Frame f, vec3 v) {
    return relief_surface(f, v, MARCH_STEEP);
}
