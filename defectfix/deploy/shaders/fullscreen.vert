#version 330 core
// defectfix: minimal vertex shader (the role of the seed's Listing S.1, fixed.vert).
//
// Draws one triangle that covers the whole viewport, from gl_VertexID alone (no vertex buffer):
// vertices 0, 1, 2 land at clip coordinates (-1, -1), (3, -1), (-1, 3). The fragment shaders
// work from gl_FragCoord, so no texture coordinate is passed on: a fragment at gl_FragCoord
// (i + 0.5, j + 0.5) is pixel (column i, framebuffer row j) exactly.
void main() {
    vec2 corner = vec2(float((gl_VertexID & 1) << 2), float((gl_VertexID & 2) << 1)) - 1.0;
    gl_Position = vec4(corner, 0.0, 1.0);
}
