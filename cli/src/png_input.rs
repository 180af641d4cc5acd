//! Camera frames from PNG files (`failpatch run --image CAMERA=frame.png`), with the
//! caps of contract 0: a regular file of at most `MAX_PNG_BYTES`, at most
//! `MAX_IMAGE_PIXELS` pixels, checked from the header before anything is decompressed.

use failpatch::limits::{open_regular, MAX_IMAGE_PIXELS, MAX_PNG_BYTES};
use std::io::{BufRead, Seek};
use std::path::Path;

/// A decoded frame: (height, width, channels, HWC bytes).
pub type PngFrame = (usize, usize, usize, Vec<u8>);

/// An 8-bit PNG file as (height, width, channels, HWC bytes); 16-bit samples are cut to 8
/// and palettes expanded, other layouts keep their channel count (RGBA is 4).
pub fn read_png(path: &Path) -> Result<PngFrame, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    // A regular file of at most MAX_PNG_BYTES (not a FIFO or /dev/zero).
    let (file, _) = open_regular(path, MAX_PNG_BYTES).map_err(|e| err(&e))?;
    decode_png(std::io::BufReader::new(file)).map_err(|e| err(&e))
}

/// [`read_png`] on any buffered, seekable reader (the caller caps its length).
pub fn decode_png(input: impl BufRead + Seek) -> Result<PngFrame, String> {
    let mut decoder = png::Decoder::new(input);
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| e.to_string())?;
    // The pixel cap from the header, before anything is decompressed (a 1.2 MB PNG can
    // inflate to gigabytes).
    let (width, height) = (reader.info().width as usize, reader.info().height as usize);
    if width
        .checked_mul(height)
        .is_none_or(|p| p > MAX_IMAGE_PIXELS)
    {
        return Err(format!(
            "{width}x{height} is more than the limit of {MAX_IMAGE_PIXELS} pixels"
        ));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "the image is too large".to_string())?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples();
    Ok((info.height as usize, info.width as usize, channels, buf))
}
