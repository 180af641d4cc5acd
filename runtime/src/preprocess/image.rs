//! Camera frames to model images, as LeRobot 0.4.4's pi0.5 does it.
//!
//! LeRobot's robot path (`prepare_observation_for_inference`) turns a uint8 HWC frame into
//! f32 `x / 255`; `PI05Policy._preprocess_images` then calls openpi's
//! `resize_with_pad_torch` (PyTorch bilinear, `align_corners=False`, no antialias; the
//! frame keeps its aspect ratio, is centred, and the border is filled with -1.0) and
//! finally maps `x * 2 - 1`. The border is filled before that map, so it ends at -3.0, not
//! -1.0: that is what LeRobot feeds the model, so it is what we feed it too.

/// The value LeRobot pads a float frame with (before `x * 2 - 1`).
const PAD: f32 = -1.0;

/// Bilinear source indices and weights along one axis, as PyTorch's CPU
/// `compute_indices_weights_linear` (f32, `align_corners=False`). Its source index
/// `scale * (i + 0.5) - 0.5` is one fused multiply-add in the compiled kernel (the
/// rounding differs from two operations by one ulp, so the weights did too).
fn axis_weights(input: usize, output: usize) -> Vec<(usize, usize, f32, f32)> {
    if input == output {
        return (0..output).map(|i| (i, i, 1.0, 0.0)).collect();
    }
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|i| {
            let real = scale.mul_add(i as f32 + 0.5, -0.5).max(0.0);
            let i0 = (real.floor() as usize).min(input - 1);
            let l1 = (real - i0 as f32).clamp(0.0, 1.0);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// The size a frame is resized to before padding (`resize_with_pad_torch`'s arithmetic,
/// in f64 as Python's floats).
pub fn resized_size(height: usize, width: usize, out_h: usize, out_w: usize) -> (usize, usize) {
    let ratio = f64::max(width as f64 / out_w as f64, height as f64 / out_h as f64);
    (
        (height as f64 / ratio) as usize,
        (width as f64 / ratio) as usize,
    )
}

/// Writes the model image `[3, out_h, out_w]` (CHW, f32 in [-1, 1], border -3) of an HWC
/// uint8 frame with 3 channels into `out`. Sizes are checked by the caller.
pub fn frame_to_model(
    frame: &[u8],
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
    out: &mut [f32],
) {
    debug_assert_eq!(frame.len(), height * width * 3);
    debug_assert_eq!(out.len(), 3 * out_h * out_w);
    let plane = out_h * out_w;
    if height == out_h && width == out_w {
        for (p, px) in frame.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + p] = (px[c] as f32 / 255.0) * 2.0 - 1.0;
            }
        }
        return;
    }
    let (rh, rw) = resized_size(height, width, out_h, out_w);
    let (top, left) = ((out_h - rh) / 2, (out_w - rw) / 2);
    let rows = axis_weights(height, rh);
    let cols = axis_weights(width, rw);
    let value = |y: usize, x: usize, c: usize| frame[(y * width + x) * 3 + c] as f32 / 255.0;
    for c in 0..3 {
        let dst = &mut out[c * plane..(c + 1) * plane];
        dst.fill(PAD * 2.0 - 1.0);
        for (oy, &(y0, y1, wy0, wy1)) in rows.iter().enumerate() {
            for (ox, &(x0, x1, wx0, wx1)) in cols.iter().enumerate() {
                // The four-weight sum in fused multiply-adds: of the orders tried, the
                // closest to PyTorch's (within one ulp; 10 % of values differ there).
                let v = (wy0 * wx0) * value(y0, x0, c);
                let v = (wy0 * wx1).mul_add(value(y0, x1, c), v);
                let v = (wy1 * wx0).mul_add(value(y1, x0, c), v);
                let v = (wy1 * wx1).mul_add(value(y1, x1, c), v).clamp(-1.0, 1.0);
                dst[(top + oy) * out_w + left + ox] = v * 2.0 - 1.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_a_plain_scale() {
        let frame = [0u8, 255, 51, 102, 153, 204];
        let mut out = vec![0.0; 6];
        frame_to_model(&frame, 1, 2, 1, 2, &mut out);
        // HWC in, CHW out: channel 0 holds bytes 0 and 102, channel 1 255 and 153, ...
        let v = |b: u8| (b as f32 / 255.0) * 2.0 - 1.0;
        assert_eq!(out, [v(0), v(102), v(255), v(153), v(51), v(204)]);
    }

    #[test]
    fn wide_frame_is_centred_between_borders() {
        // 2 x 4 -> 4 x 4: resized to 2 x 4, one border row above and below.
        let frame = vec![255u8; 2 * 4 * 3];
        let mut out = vec![0.0; 3 * 16];
        frame_to_model(&frame, 2, 4, 4, 4, &mut out);
        // Same width, so no resize along x, and a 2-row resize to 2 rows: identity.
        for c in 0..3 {
            let p = &out[c * 16..(c + 1) * 16];
            assert!(p[..4].iter().all(|&v| v == -3.0), "{p:?}");
            assert!(p[4..12].iter().all(|&v| v == 1.0), "{p:?}");
            assert!(p[12..].iter().all(|&v| v == -3.0), "{p:?}");
        }
    }

    #[test]
    fn resized_size_keeps_the_aspect() {
        assert_eq!(resized_size(480, 640, 224, 224), (168, 224));
        assert_eq!(resized_size(100, 100, 224, 224), (224, 224));
        assert_eq!(resized_size(224, 100, 224, 224), (224, 100));
    }
}
