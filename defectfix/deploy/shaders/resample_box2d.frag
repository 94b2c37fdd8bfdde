#version 330 core
// defectfix: single-pass resampling with a non-separable 2D box filter (what the seed's
// Appendix C, Listing S.4, does for Doom 3).
//
// Like resample.frag, but instead of reading a prefiltered view it averages an Nx x Ny grid of
// bilinear taps of the raw view around the ray's screen point (eq. S.1), spanning the eq. S.2
// lengths: Nx * Ny lookups per panel pixel instead of one (plus Nx + Ny per view texel for the
// two-pass prefilter). Kept to compare the cost of the two (Figure S.7).
#include "panel_to_screen.frag"

uniform sampler2D viewTexture;   // the raw view
uniform vec2  antialiasLength;   // [p_v] box lengths along u and v (normalized texture units)
uniform ivec2 antialiasSamples;  // taps (Nx, Ny), each at least 2

out vec4 panelColor;

void main() {
    vec2 uv;
    if (!screenCoordinate(uv)) {
        panelColor = vec4(0.0, 0.0, 0.0, 1.0);
        return;
    }
    vec2 spacing = antialiasLength / vec2(antialiasSamples - 1);
    vec2 start = uv - 0.5 * antialiasLength;
    vec3 sum = vec3(0.0);
    for (int j = 0; j < antialiasSamples.y; ++j) {
        for (int i = 0; i < antialiasSamples.x; ++i) {
            sum += texture(viewTexture, start + spacing * vec2(float(i), float(j))).rgb;
        }
    }
    panelColor = vec4(sum / float(antialiasSamples.x * antialiasSamples.y), 1.0);
}
