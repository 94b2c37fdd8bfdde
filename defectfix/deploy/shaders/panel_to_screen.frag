// defectfix: shared part of the resampling fragment shaders; no main() of its own.
//
// The loader (defectfix.deploy.gl.shader_source) splices this file in place of a shader's include
// line for it (GLSL 3.30 has no include directive; the bundle's shaders are written out
// already spliced, so a runtime compiles them as they are).
//
// Every uniform is one field of defectfix.optics.DisplayGeometry (lengths in mm, angles in
// radians); uniforms.json in a bundle lists their values with units.
//
// Eq. S.1 (Lanman & Luebke 2013, supplement, Appendix B.1): the ray from the pixel at x_s
// through the optical centre x_l of the lens the pixel is seen through meets the virtual screen
// at distance d_v from the eye at
//     x_v = x_l + ((d_v - d_e) / d_l) (x_s - x_l) - o_v,
// which is looked up in the view texture (screen of size w_v centred on o_v).

uniform vec2  displayResolution;    // panel size in pixels (W, H)
uniform vec2  displaySize;          // [w_s] active area (mm)
uniform int   displayOrientation;   // 0: upright, 1: inverted (mounted rotated by 180 degrees)
uniform bool  flipY;                // false: framebuffer row 0 holds panel row 0 (the top row);
                                    // true: panel row 0 at the top of a bottom-up GL window
uniform float microlensPitch;       // [w_l] lens pitch (mm)
uniform float microlensGap;         // [d_l] lens array to display (mm)
uniform float microlensRotation;    // rotation of the lens grid about the optical axis (rad)
uniform vec2  microlensOffset;      // lateral offset of the lens grid (mm)
uniform float eyeRelief;            // [d_e] pupil to lens array (mm)
uniform float elementalImagePitch;  // [Delta w_s] = w_l (d_e + d_l) / d_e (mm)
uniform vec2  screenSize;           // [w_v] virtual screen size (mm)
uniform float screenDistance;       // [d_v] eye to virtual screen (mm)
uniform vec2  screenOffset;         // [o_v] virtual screen centre (mm)
uniform bool  excludeBorder;        // black out elemental images cut by the display border

// Half-extent slack (mm) when deciding whether an elemental image lies on the display.
const float BORDER_SLACK_MM = 1e-5;

// x_s: physical position (mm, x right, y up) of this fragment's pixel centre.
vec2 pixelPosition() {
    float row = flipY ? displayResolution.y - gl_FragCoord.y : gl_FragCoord.y;  // row + 0.5
    vec2 pitch = displaySize / displayResolution;
    vec2 position = vec2(gl_FragCoord.x - 0.5 * displayResolution.x,
                         0.5 * displayResolution.y - row) * pitch;
    return displayOrientation == 1 ? -position : position;
}

// R = [[cos, -sin], [sin, cos]] (GLSL matrices are built column by column).
mat2 lensRotation() {
    float c = cos(microlensRotation);
    float s = sin(microlensRotation);
    return mat2(c, s, -s, c);
}

// Integer index k of the lens whose pupil-centred elemental image holds the display point x_s:
// the lens grid magnified by Delta w_s / w_l, i.e. projected from the centre of the eye box.
vec2 lensIndex(vec2 x_s, mat2 R) {
    float magnify = elementalImagePitch / microlensPitch;
    return roundEven(R * (x_s - magnify * microlensOffset) / elementalImagePitch);
}

// x_l: optical centre of lens k on the lens plane, R^T w_l k + offset.
vec2 lensCentre(vec2 k, mat2 R) {
    return transpose(R) * (microlensPitch * k) + microlensOffset;
}

// Whether lens k's elemental image (a square of side Delta w_s, rotated) lies wholly on the display.
bool elementalImageInside(vec2 x_l) {
    vec2 centre = x_l * (elementalImagePitch / microlensPitch);
    float half_extent = 0.5 * elementalImagePitch
                        * (abs(cos(microlensRotation)) + abs(sin(microlensRotation)));
    return all(lessThanEqual(abs(centre) + half_extent, 0.5 * displaySize + BORDER_SLACK_MM));
}

// Texture coordinate (u right, v down the view's rows) of this fragment's ray on the virtual
// screen (eq. S.1). Returns false where the panel pixel shows black: the ray misses the screen
// (its border counts as outside) or, with excludeBorder, its elemental image is cut.
bool screenCoordinate(out vec2 uv) {
    mat2 R = lensRotation();
    vec2 x_s = pixelPosition();
    vec2 x_l = lensCentre(lensIndex(x_s, R), R);
    vec2 x_v = x_l + ((screenDistance - eyeRelief) / microlensGap) * (x_s - x_l) - screenOffset;
    uv = vec2(x_v.x / screenSize.x + 0.5, 0.5 - x_v.y / screenSize.y);
    bool onScreen = all(greaterThan(uv, vec2(0.0))) && all(lessThan(uv, vec2(1.0)));
    return onScreen && (!excludeBorder || elementalImageInside(x_l));
}
