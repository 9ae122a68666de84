//! Crop tensors of analytic surfaces, for tests and benchmarks of the geometry (normals, seal
//! scores, the seal filter): what the crop would make of a camera looking at a known surface.

use dynamo_contract::{boxed_zeroed, CropTensor, GridToPixel, GRID, GRID_CELLS};

/// A metric-mode tensor of a camera with focal length `fx_px` (1 px per grid cell, principal
/// point at the grid centre) looking at a surface given as the depth `z` (metres) along the
/// ray through each cell, `depth(dx, dy)` with `dx = (col - 128) / fx`, `dy = (row - 128) /
/// fx`; `None` leaves the cell empty. Every surface cell is target.
pub fn surface_tensor(fx_px: f32, depth: impl Fn(f32, f32) -> Option<f32>) -> Box<CropTensor> {
    let mut t = boxed_zeroed::<CropTensor>();
    let centre = (GRID / 2) as f32;
    t.intrinsics = [fx_px, fx_px, centre, centre];
    t.mode = 1;
    t.grid_to_pixel = GridToPixel {
        origin_u: 0.0,
        origin_v: 0.0,
        step_px: 1.0,
        reserved: 0.0,
    };
    let mut cells = 0u32;
    for r in 0..GRID {
        for c in 0..GRID {
            let cell = r * GRID + c;
            let (dx, dy) = ((c as f32 - centre) / fx_px, (r as f32 - centre) / fx_px);
            if let Some(z) = depth(dx, dy) {
                t.data[cell] = dx * z;
                t.data[GRID_CELLS + cell] = dy * z;
                t.data[2 * GRID_CELLS + cell] = z;
                t.data[3 * GRID_CELLS + cell] = 1.0;
                t.valid[cell] = 1;
                cells += 1;
            }
        }
    }
    t.target_id = 1;
    t.target_cells = cells;
    t
}
