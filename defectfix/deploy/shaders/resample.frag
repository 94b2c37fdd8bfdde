#version 330 core
// defectfix: resampling fragment shader (the role of the seed's Listing S.2, resample.frag).
//
// Draws the panel image m0: each panel pixel takes the colour of the view where its ray meets
// the virtual screen (eq. S.1), bilinear with clamp-to-edge (set GL_LINEAR and
// GL_CLAMP_TO_EDGE on viewTexture), black where it sees no screen. Bind the prefiltered view
// (antialias.frag, two passes) for the eq. S.2 anti-aliasing.
#include "panel_to_screen.frag"

uniform sampler2D viewTexture;  // the view; texel row 0 = image row 0 (the top of the image)

out vec4 panelColor;

void main() {
    vec2 uv;
    panelColor = screenCoordinate(uv) ? vec4(texture(viewTexture, uv).rgb, 1.0)
                                      : vec4(0.0, 0.0, 0.0, 1.0);
}
