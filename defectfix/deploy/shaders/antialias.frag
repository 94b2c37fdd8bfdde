#version 330 core
// defectfix: one pass of the separable anti-aliasing prefilter (the role of the seed's
// Listing S.3, antialias.frag); draw it twice, horizontally then vertically, into float
// textures of the view's size.
//
// Eq. S.2: the box length is one panel pixel magnified onto the virtual screen, in normalized
// texture units, p_v = ((d_v - d_e) / d_l) (p / w_v). The box is the mean of N bilinear taps
// spaced p_v / (N - 1) apart and centred on the output texel.

uniform sampler2D sourceTexture;  // the view (first pass) or the first pass's output
uniform int   antialiasDirection; // 0: along u (horizontal), 1: along v (vertical)
uniform float antialiasLength;    // [p_v] box length (normalized texture units)
uniform int   antialiasSamples;   // taps N, at least 2

out vec4 filteredColor;

void main() {
    vec2 uv = gl_FragCoord.xy / vec2(textureSize(sourceTexture, 0));
    vec2 axis = antialiasDirection == 0 ? vec2(1.0, 0.0) : vec2(0.0, 1.0);
    float spacing = antialiasLength / float(antialiasSamples - 1);
    vec3 sum = vec3(0.0);
    for (int i = 0; i < antialiasSamples; ++i) {
        float offset = spacing * float(i) - 0.5 * antialiasLength;
        sum += texture(sourceTexture, uv + offset * axis).rgb;
    }
    filteredColor = vec4(sum / float(antialiasSamples), 1.0);
}
