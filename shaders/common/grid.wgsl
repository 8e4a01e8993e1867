// Dispatches larger than the 65535-workgroup limit of one dimension are laid out in 2D by the
// host (`gpu::grid`); this recovers the linear workgroup index.
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}
