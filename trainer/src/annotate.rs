//! VLM annotation of deployment rollouts: `failpatch annotate prepare` turns raw rollout
//! episodes into one contact sheet and one prompt pair per rollout, ready to send to any
//! vision-language model; `failpatch annotate ingest` validates the model's answers and
//! writes `labels.json` ([`Labels`], the format of [`crate::data`]).
//!
//! **Raw rollout episode** (before caching; one safetensors file per rollout):
//! | item | kind | meaning |
//! |---|---|---|
//! | `frames` | tensor U8 `[C, h, w, 3]` | one RGB camera frame per chunk, taken at the chunk's first step |
//! | `task` | header metadata, string | task id or name |
//! | `success` | header metadata, `"1"` or `"0"` | terminal outcome measured by the environment |
//! | `instruction` | header metadata, optional string | the language instruction (the task stands in when absent) |
//! | `format` | header metadata, optional | when present it must be [`EPISODE_FORMAT`] |
//!
//! This is the raw rollout episode that `failpatch cache` ([`crate::cache`]) reads, where
//! `frames` is optional; here it is required and every other tensor (`obs.*`) is ignored.
//!
//! The rollout index of an episode is its position in the list given to `prepare`: a
//! directory contributes its `*.safetensors` files sorted by file name, files count in the
//! order given. It must be the rollout order of the cached rollouts file
//! (`failpatch-rollouts`), since `labels.json` is indexed by it.
//!
//! **Prepared directory** (`prepare --out DIR`):
//! - `DIR/manifest.json`: `{"format": "failpatch-annotate", "version": 1, "rollouts": R,
//!   "episodes": [path, ...]}`;
//! - per rollout `DIR/rollout_NNNN/` (`NNNN` = rollout index, 4 digits or more):
//!   `contact_sheet.png` (see [`SheetLayout`]), `system_prompt.txt`, `user_prompt.txt` and
//!   `request.json` ([`Request`]: paths, prompts, rollout index, chunk count, outcome and
//!   the JSON Schema of the answer).
//!
//! **Answers** (`ingest --answers A`), one JSON object per rollout ([`Answer`]); it may be
//! wrapped in markdown fences or surrounded by prose (see [`extract_json`]). `A` is either
//! a directory holding, per rollout, the first of `rollout_NNNN/answer.json`,
//! `rollout_NNNN/answer.txt`, `rollout_NNNN.json`, `rollout_NNNN.txt` (so `A` may be the
//! prepared directory itself), or one JSON file: an array whose element `i` is rollout
//! `i`'s answer (an object, or a string holding the model's raw reply), or an object keyed
//! by rollout (`"3"`, `"0003"` or `"rollout_0003"`), or, for a single rollout, the answer
//! object itself.
//!
//! The prompts are ours, written from the paper's protocol (its wording was not
//! available): an expert manipulation analyst reads an ordered contact sheet (one
//! head-camera frame per chunk for rollouts of at most [`DEFAULT_MAX_TILES`] chunks, else
//! that many evenly spaced chunks; shorter side 224 px; every tile labelled with its
//! 0-based chunk index) with the task instruction and the terminal outcome. A failure's
//! onset is the earliest chunk where a visible, actionable mistake or wrong commitment
//! begins that will likely cause the failure if not corrected (not the moment it becomes
//! irreversible; with several errors, the first). A success is reliable only without a
//! visually apparent substantive deviation (failed grasp, collision, incorrect placement,
//! wrong object, prolonged stall, retry); short jitter that does not disrupt progress does
//! not count. The answer: `failure_onset_chunk` (int|null), `confidence` (0-1),
//! `failure_type` (string|null), `notes`, `reliable_success` (bool|null): for a failure
//! `reliable_success` is null, for a success onset and type are null, and a field the
//! frames cannot decide is null with the reason in `notes`. A failure without an onset is
//! accepted (with its reason), counted, and left out of H+ and H- ([`crate::prep`]).

use crate::data::{DataError, Labels, RolloutLabel, RolloutSet};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Optional `format` metadata of a raw episode file.
pub const EPISODE_FORMAT: &str = "failpatch-episode";
/// `format` of `manifest.json`.
pub const MANIFEST_FORMAT: &str = "failpatch-annotate";
/// `format` of `request.json`.
pub const REQUEST_FORMAT: &str = "failpatch-annotate-request";
/// Default length of a frame's shorter side on the contact sheet (pixels).
pub const DEFAULT_SHORT_SIDE: usize = 224;
/// Default largest number of tiles on a contact sheet: every chunk up to this many, else
/// this many evenly spaced chunks.
pub const DEFAULT_MAX_TILES: usize = 24;
/// Height of the label strip above every frame (pixels).
pub const LABEL_HEIGHT: usize = 32;
/// Gap between cells and around the sheet (pixels).
pub const SHEET_GAP: usize = 8;
/// Each font pixel is drawn as a `FONT_SCALE x FONT_SCALE` block.
pub const FONT_SCALE: usize = 3;
/// Sheet background colour.
pub const BACKGROUND: [u8; 3] = [24, 24, 24];
/// Label text colour.
pub const TEXT_COLOUR: [u8; 3] = [255, 255, 255];
/// The keys of an answer, in schema order.
pub const ANSWER_KEYS: [&str; 5] = [
    "failure_onset_chunk",
    "confidence",
    "failure_type",
    "notes",
    "reliable_success",
];

/// Why a raw episode file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// The file or directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a valid episode.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A required header metadata key is missing.
    #[error("{path}: header metadata `{key}` is missing")]
    MissingMetadata {
        /// The file.
        path: PathBuf,
        /// The key.
        key: &'static str,
    },
    /// `success` is neither `"1"` nor `"0"`.
    #[error(
        "{path}: header metadata `success` is {value:?}, expected \"1\" or \"0\" (unknown outcome)"
    )]
    UnknownOutcome {
        /// The file.
        path: PathBuf,
        /// The value found.
        value: String,
    },
    /// No episode file was found.
    #[error("no episode (*.safetensors) found in {inputs}")]
    NoEpisodes {
        /// The inputs, joined.
        inputs: String,
    },
}

/// Why `annotate prepare` failed.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    /// An episode could not be read.
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    /// An output could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The output.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("{path}: PNG encoding failed: {reason}")]
    Png {
        /// The output.
        path: PathBuf,
        /// The encoder's message.
        reason: String,
    },
    /// A configuration value is out of range.
    #[error("{0}")]
    Config(String),
}

/// What is wrong with one rollout's request or answer; every variant names the rollout
/// and, where there is one, the field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum AnswerError {
    /// No answer file or entry for the rollout.
    #[error("rollout {rollout}: no answer found (looked for {looked_for})")]
    Missing {
        /// The rollout index.
        rollout: usize,
        /// Where it was looked for.
        looked_for: String,
    },
    /// The answer or request file could not be read.
    #[error("rollout {rollout}: {path}: {reason}")]
    Unreadable {
        /// The rollout index.
        rollout: usize,
        /// The file.
        path: PathBuf,
        /// The OS or parser error.
        reason: String,
    },
    /// The answer holds no JSON object.
    #[error("rollout {rollout}: the answer is not a JSON object: {reason}")]
    NotJson {
        /// The rollout index.
        rollout: usize,
        /// What is wrong.
        reason: String,
    },
    /// A field of the schema is absent.
    #[error("rollout {rollout}: field `{field}` is missing")]
    MissingField {
        /// The rollout index.
        rollout: usize,
        /// The field.
        field: &'static str,
    },
    /// A field has the wrong JSON type.
    #[error("rollout {rollout}: field `{field}` is {found}, expected {expected}")]
    WrongType {
        /// The rollout index.
        rollout: usize,
        /// The field.
        field: &'static str,
        /// The expected type.
        expected: &'static str,
        /// The value found.
        found: String,
    },
    /// `failure_onset_chunk` is outside `0..C`.
    #[error("rollout {rollout}: field `failure_onset_chunk` is {onset}, outside the rollout's chunks 0..{chunks}")]
    OnsetOutOfRange {
        /// The rollout index.
        rollout: usize,
        /// The onset given.
        onset: i128,
        /// C.
        chunks: usize,
    },
    /// `confidence` is outside `[0, 1]`.
    #[error("rollout {rollout}: field `confidence` is {value}, outside [0, 1]")]
    ConfidenceOutOfRange {
        /// The rollout index.
        rollout: usize,
        /// The value given.
        value: f64,
    },
    /// A field is null (undecided) without a reason in `notes`.
    #[error("rollout {rollout}: field `{field}` is null (undecided), but `notes` gives no reason")]
    NullWithoutReason {
        /// The rollout index.
        rollout: usize,
        /// The null field.
        field: &'static str,
    },
    /// A successful rollout with an onset.
    #[error("rollout {rollout}: field `failure_onset_chunk` is {onset}, but the rollout succeeded (a success has none: null)")]
    SuccessWithOnset {
        /// The rollout index.
        rollout: usize,
        /// The onset given.
        onset: usize,
    },
    /// A failed rollout marked as a reliable success.
    #[error("rollout {rollout}: field `reliable_success` is true, but the rollout failed")]
    ReliableFailure {
        /// The rollout index.
        rollout: usize,
    },
    /// The request's outcome is neither success nor failure.
    #[error("rollout {rollout}: field `success` of request.json is {found}, expected true or false (unknown outcome)")]
    UnknownOutcome {
        /// The rollout index.
        rollout: usize,
        /// The value found.
        found: String,
    },
    /// Another field of `request.json` is wrong.
    #[error("rollout {rollout}: field `{field}` of request.json: {reason}")]
    BadRequest {
        /// The rollout index.
        rollout: usize,
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Why `annotate ingest` failed.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// `manifest.json` or the answers file is malformed.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Some answers are invalid (all of them are listed).
    #[error("{} of {total} answers are invalid:\n  {}", errors.len(), errors.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n  "))]
    Answers {
        /// One error per invalid rollout.
        errors: Vec<AnswerError>,
        /// Rollouts in the prepared directory.
        total: usize,
    },
    /// The prepared episodes disagree with the cached rollouts file.
    #[error("rollout {rollout}: the episode has {prepared} chunks, the rollouts file {cached}")]
    ChunkCount {
        /// The rollout index.
        rollout: usize,
        /// C of the episode.
        prepared: usize,
        /// Chunks in the rollouts file.
        cached: usize,
    },
    /// The labels disagree with the cached rollouts file.
    #[error(transparent)]
    Data(#[from] DataError),
}

/// One raw rollout episode (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Task id or name.
    pub task: String,
    /// Terminal outcome.
    pub success: bool,
    /// Language instruction, if recorded.
    pub instruction: Option<String>,
    /// C, frames (= chunks).
    pub chunks: usize,
    /// h.
    pub height: usize,
    /// w.
    pub width: usize,
    /// `[C, h, w, 3]` RGB bytes.
    pub frames: Vec<u8>,
}

fn io_episode(path: &Path) -> impl FnOnce(std::io::Error) -> EpisodeError + '_ {
    move |source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Episode {
    /// Frame `i`, `[h, w, 3]`.
    pub fn frame(&self, i: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.frames[i * n..(i + 1) * n]
    }

    /// The instruction, or the task when none was recorded.
    pub fn instruction_or_task(&self) -> &str {
        self.instruction.as_deref().unwrap_or(&self.task)
    }

    /// Reads an episode file.
    pub fn load(path: &Path) -> Result<Self, EpisodeError> {
        let invalid = |reason: String| EpisodeError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(io_episode(path))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| invalid(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if let Some(format) = meta.get("format") {
            if format != EPISODE_FORMAT {
                return Err(invalid(format!(
                    "header metadata format {format:?}, expected {EPISODE_FORMAT:?}"
                )));
            }
        }
        let task = meta
            .get("task")
            .cloned()
            .ok_or(EpisodeError::MissingMetadata {
                path: path.to_path_buf(),
                key: "task",
            })?;
        let success = match meta.get("success").map(String::as_str) {
            Some("1") => true,
            Some("0") => false,
            Some(other) => {
                return Err(EpisodeError::UnknownOutcome {
                    path: path.to_path_buf(),
                    value: other.to_string(),
                })
            }
            None => {
                return Err(EpisodeError::MissingMetadata {
                    path: path.to_path_buf(),
                    key: "success",
                })
            }
        };
        let file = SafeTensors::deserialize(&bytes).map_err(|e| invalid(e.to_string()))?;
        let view = file
            .tensor("frames")
            .map_err(|_| invalid("tensor `frames` is missing".into()))?;
        let shape = view.shape().to_vec();
        if view.dtype() != Dtype::U8 || shape.len() != 4 || shape[3] != 3 {
            return Err(invalid(format!(
                "tensor `frames` is {:?} {shape:?}, expected U8 [C, h, w, 3]",
                view.dtype()
            )));
        }
        if shape[..3].contains(&0) {
            return Err(invalid(format!("tensor `frames` {shape:?} is empty")));
        }
        Ok(Self {
            task,
            success,
            instruction: meta.get("instruction").cloned(),
            chunks: shape[0],
            height: shape[1],
            width: shape[2],
            frames: view.data().to_vec(),
        })
    }

    /// Writes an episode file (with `format` = [`EPISODE_FORMAT`]).
    pub fn save(&self, path: &Path) -> Result<(), EpisodeError> {
        let invalid = |reason: String| EpisodeError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        let mut meta = HashMap::from([
            ("format".to_string(), EPISODE_FORMAT.to_string()),
            ("task".to_string(), self.task.clone()),
            (
                "success".to_string(),
                if self.success { "1" } else { "0" }.to_string(),
            ),
        ]);
        if let Some(instruction) = &self.instruction {
            meta.insert("instruction".to_string(), instruction.clone());
        }
        let view = TensorView::new(
            Dtype::U8,
            vec![self.chunks, self.height, self.width, 3],
            &self.frames,
        )
        .map_err(|e| invalid(e.to_string()))?;
        safetensors::serialize_to_file([("frames", view)], Some(meta), path)
            .map_err(|e| invalid(e.to_string()))
    }
}

/// The episode files named by `inputs`, in rollout order (see the module docs).
pub fn episode_paths(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, EpisodeError> {
    let mut paths = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(io_episode(input))?
                .filter_map(|entry| entry.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "safetensors"))
                .collect();
            found.sort();
            paths.extend(found);
        } else {
            paths.push(input.clone());
        }
    }
    if paths.is_empty() {
        return Err(EpisodeError::NoEpisodes {
            inputs: inputs
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    Ok(paths)
}

/// `(height, width)` of a `h x w` frame scaled so that its shorter side is `short_side`
/// (the longer side rounded to the nearest pixel).
pub fn scaled_size(height: usize, width: usize, short_side: usize) -> (usize, usize) {
    let round_div = |a: usize, b: usize| (a + b / 2) / b;
    if height <= width {
        (short_side, round_div(width * short_side, height).max(1))
    } else {
        (round_div(height * short_side, width).max(1), short_side)
    }
}

/// Per output index of one axis, the source indices and weights (summing to 1): area
/// (box) filtering when shrinking, bilinear with pixel-centre alignment when growing.
fn axis_weights(from: usize, to: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = from as f64 / to as f64;
    (0..to)
        .map(|j| {
            if to < from {
                let (lo, hi) = (j as f64 * scale, (j + 1) as f64 * scale);
                let mut taps = Vec::new();
                let mut i = lo.floor() as usize;
                while (i as f64) < hi && i < from {
                    let overlap = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
                    if overlap > 0.0 {
                        taps.push((i, (overlap / scale) as f32));
                    }
                    i += 1;
                }
                taps
            } else {
                let x = ((j as f64 + 0.5) * scale - 0.5).clamp(0.0, (from - 1) as f64);
                let i0 = x.floor() as usize;
                let i1 = (i0 + 1).min(from - 1);
                let f = (x - i0 as f64) as f32;
                if f == 0.0 || i1 == i0 {
                    vec![(i0, 1.0)]
                } else {
                    vec![(i0, 1.0 - f), (i1, f)]
                }
            }
        })
        .collect()
}

/// Resizes an RGB image `[h, w, 3]` to `[out_h, out_w, 3]` (area filtering along an axis
/// that shrinks, bilinear along one that grows). All sizes must be non-zero.
pub fn resize_rgb(
    src: &[u8],
    height: usize,
    width: usize,
    out_height: usize,
    out_width: usize,
) -> Vec<u8> {
    let wx = axis_weights(width, out_width);
    let wy = axis_weights(height, out_height);
    // Horizontal pass into f32 rows, then vertical pass.
    let mut rows = vec![0f32; height * out_width * 3];
    for y in 0..height {
        let src_row = &src[y * width * 3..(y + 1) * width * 3];
        for (x, taps) in wx.iter().enumerate() {
            for c in 0..3 {
                rows[(y * out_width + x) * 3 + c] = taps
                    .iter()
                    .map(|&(i, w)| w * src_row[i * 3 + c] as f32)
                    .sum();
            }
        }
    }
    let mut out = vec![0u8; out_height * out_width * 3];
    for (y, taps) in wy.iter().enumerate() {
        for x in 0..out_width * 3 {
            let v: f32 = taps
                .iter()
                .map(|&(i, w)| w * rows[i * out_width * 3 + x])
                .sum();
            out[y * out_width * 3 + x] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The 5 x 7 glyph of `ch` (rows top to bottom, bit 4 = leftmost column); the font holds
/// the digits, the letters of "chunk" and the space.
pub fn glyph(ch: char) -> Option<[u8; 7]> {
    Some(match ch {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12],
        ' ' => [0; 7],
        _ => return None,
    })
}

/// The label drawn above frame `i`.
pub fn chunk_label(i: usize) -> String {
    format!("chunk {i}")
}

/// Draws `text` with the embedded font at `(x, y)` (top-left) into an RGB image of width
/// `width`, clipped to `x..x_end` and the image; characters outside the font draw a box.
fn draw_text(image: &mut [u8], width: usize, x: usize, y: usize, x_end: usize, text: &str) {
    let height = image.len() / (width * 3);
    for (k, ch) in text.chars().enumerate() {
        let rows = glyph(ch).unwrap_or([0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F]);
        let gx = x + k * 6 * FONT_SCALE;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) == 0 {
                    continue;
                }
                for dy in 0..FONT_SCALE {
                    for dx in 0..FONT_SCALE {
                        let (px, py) = (gx + col * FONT_SCALE + dx, y + r * FONT_SCALE + dy);
                        if px < x_end.min(width) && py < height {
                            image[(py * width + px) * 3..(py * width + px) * 3 + 3]
                                .copy_from_slice(&TEXT_COLOUR);
                        }
                    }
                }
            }
        }
    }
}

/// Where everything sits on a contact sheet: a grid of `columns` cells per row in
/// reading order, each cell a [`LABEL_HEIGHT`] label strip ("chunk i") above the resized
/// frame, [`SHEET_GAP`] pixels between cells and around the sheet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SheetLayout {
    /// C, frames on the sheet.
    pub chunks: usize,
    /// Cells per row.
    pub columns: usize,
    /// Rows of cells.
    pub rows: usize,
    /// Width of a resized frame.
    pub frame_width: usize,
    /// Height of a resized frame.
    pub frame_height: usize,
}

impl SheetLayout {
    /// The layout for `chunks` frames of `frame_height x frame_width` (already resized);
    /// `columns` 0 picks `ceil(sqrt(chunks))`.
    pub fn new(chunks: usize, frame_height: usize, frame_width: usize, columns: usize) -> Self {
        let columns = if columns == 0 {
            (1..).find(|c| c * c >= chunks).unwrap_or(1)
        } else {
            columns
        }
        .clamp(1, chunks.max(1));
        Self {
            chunks,
            columns,
            rows: chunks.div_ceil(columns),
            frame_width,
            frame_height,
        }
    }

    /// Sheet width in pixels.
    pub fn width(&self) -> usize {
        SHEET_GAP + self.columns * (self.frame_width + SHEET_GAP)
    }

    /// Sheet height in pixels.
    pub fn height(&self) -> usize {
        SHEET_GAP + self.rows * (LABEL_HEIGHT + self.frame_height + SHEET_GAP)
    }

    /// Top-left `(x, y)` of the label strip of chunk `i`.
    pub fn label_origin(&self, i: usize) -> (usize, usize) {
        let (col, row) = (i % self.columns, i / self.columns);
        (
            SHEET_GAP + col * (self.frame_width + SHEET_GAP),
            SHEET_GAP + row * (LABEL_HEIGHT + self.frame_height + SHEET_GAP),
        )
    }

    /// Top-left `(x, y)` of the frame of chunk `i`.
    pub fn frame_origin(&self, i: usize) -> (usize, usize) {
        let (x, y) = self.label_origin(i);
        (x, y + LABEL_HEIGHT)
    }
}

/// The chunks shown on a sheet of at most `max_tiles` tiles: all `chunks` when they fit,
/// else `max_tiles` evenly spaced ones from the first to the last
/// (`round(j (C - 1) / (max_tiles - 1))`).
pub fn shown_chunks(chunks: usize, max_tiles: usize) -> Vec<usize> {
    if chunks <= max_tiles || max_tiles == 0 {
        return (0..chunks).collect();
    }
    if max_tiles == 1 {
        return vec![0];
    }
    let span = (chunks - 1) as f64 / (max_tiles - 1) as f64;
    (0..max_tiles)
        .map(|j| (j as f64 * span).round() as usize)
        .collect()
}

/// Renders the contact sheet of an episode: the frames of `shown` (chunk indices, in
/// order) resized so that their shorter side is `short_side`, tile j labelled
/// "chunk shown[j]"; returns the layout and the RGB bytes.
pub fn contact_sheet(
    episode: &Episode,
    shown: &[usize],
    short_side: usize,
    columns: usize,
) -> (SheetLayout, Vec<u8>) {
    let (fh, fw) = scaled_size(episode.height, episode.width, short_side);
    let layout = SheetLayout::new(shown.len(), fh, fw, columns);
    let (width, height) = (layout.width(), layout.height());
    let mut image: Vec<u8> = BACKGROUND
        .iter()
        .copied()
        .cycle()
        .take(width * height * 3)
        .collect();
    for (i, &chunk) in shown.iter().enumerate() {
        let frame = resize_rgb(episode.frame(chunk), episode.height, episode.width, fh, fw);
        let (x, y) = layout.frame_origin(i);
        for r in 0..fh {
            let dst = ((y + r) * width + x) * 3;
            image[dst..dst + fw * 3].copy_from_slice(&frame[r * fw * 3..(r + 1) * fw * 3]);
        }
        let (lx, ly) = layout.label_origin(i);
        let text_y = ly + (LABEL_HEIGHT - 7 * FONT_SCALE) / 2;
        draw_text(
            &mut image,
            width,
            lx + 2,
            text_y,
            lx + fw,
            &chunk_label(chunk),
        );
    }
    (layout, image)
}

/// Writes an 8-bit RGB PNG.
pub fn write_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<(), PrepareError> {
    let png_error = |e: png::EncodingError| PrepareError::Png {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let (w, h) = match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => {
            return Err(PrepareError::Config(format!(
                "{}: {width} x {height} is too large for a PNG",
                path.display()
            )))
        }
    };
    let file = std::fs::File::create(path).map_err(|source| PrepareError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(png_error)?;
    writer.write_image_data(rgb).map_err(png_error)?;
    writer.finish().map_err(png_error)
}

/// The system prompt (ours, from the paper's protocol; see the module docs).
pub fn system_prompt() -> &'static str {
    "You are an expert analyst of robot manipulation. You review rollouts of a \
vision-language-action policy and judge, from camera frames alone, where things start to go \
wrong.

The policy works in chunks: from one observation it predicts a short sequence of actions, \
executes it, then plans again from a new observation. You see an ordered contact sheet: one \
head-camera frame per chunk, taken when the chunk starts, in temporal order (left to right, \
then top to bottom). Every tile carries its 0-based chunk index (\"chunk 0\", \"chunk 1\", \
...). Long rollouts show an evenly spaced subset of their chunks; the labels then skip \
indices, and the index on a tile is always the chunk's true index. You are also given the \
task instruction and the terminal outcome, which the environment measured: take it as \
given and do not judge it again.

For a FAILED rollout, find the failure onset chunk: the earliest chunk at which a visible, \
actionable mistake or wrong commitment begins that will likely cause the failure if nobody \
corrects it. Examples: an approach aimed beside the object, a grasp closing on nothing or on \
the wrong part, reaching for the wrong object, a collision, an object starting to slip, \
a placement heading to the wrong spot, the arm stopping its progress. Mark where the \
mistake begins, not the later moment at which it can no longer be undone. When there are \
several mistakes, mark the first one. If the very first frame already shows it, the onset \
is chunk 0.

For a SUCCESSFUL rollout, decide whether it is a reliable success: reliable only if the \
frames show no visually apparent substantive deviation, that is no failed or repeated \
grasp, no collision, no incorrect placement that had to be fixed, no wrong object, no \
prolonged stall and no retry. Brief jitter or hesitation that does not disrupt progress \
does not count as a deviation.

If the frames do not let you decide a field (the onset of a failure, or the reliability of \
a success), set that field to null and say why in notes; do not guess.

Answer with one JSON object and nothing else (no prose, no markdown), with exactly these \
keys: failure_onset_chunk, confidence, failure_type, notes, reliable_success."
}

/// The JSON form of the answer, shown in the user prompt (`chunks` = C).
pub fn answer_template(chunks: usize) -> String {
    let last = chunks.saturating_sub(1);
    format!(
        "{{
  \"failure_onset_chunk\": <failure: integer from 0 to {last} (a chunk index), or null if the frames cannot decide; success: null>,
  \"confidence\": <number from 0 to 1: how sure you are of your answer (the onset for a failure, the reliability for a success)>,
  \"failure_type\": <failure: short category such as \"missed_grasp\", \"slip_or_drop\", \"collision\", \"misalignment\", \"wrong_object\", \"wrong_placement\", \"stalled\", \"other\", or null if undecided; success: null>,
  \"notes\": <string: one or two sentences on what you see at the onset, or why the success is or is not reliable; the reason for any null field>,
  \"reliable_success\": <success: true or false, or null if the frames cannot decide; failure: null>
}}"
    )
}

/// The user prompt of one rollout: the instruction, the outcome, the chunks on the sheet
/// (`shown`, of `chunks` in all) and the exact answer schema.
pub fn user_prompt(instruction: &str, success: bool, chunks: usize, shown: &[usize]) -> String {
    let last = chunks.saturating_sub(1);
    let (outcome, question, rules) = if success {
        (
            "SUCCESS: the robot completed the task.",
            "Decide whether this is a reliable success: no visually apparent substantive deviation (failed grasp, collision, incorrect placement, wrong object, prolonged stall, retry); brief jitter that does not disrupt progress does not count.",
            "failure_onset_chunk must be null; failure_type must be null; reliable_success is true, false, or null when the frames cannot decide (give the reason in notes).".to_string(),
        )
    } else {
        (
            "FAILURE: the robot did not complete the task.",
            "Find the failure onset chunk: the earliest chunk where a visible, actionable mistake or wrong commitment begins that will likely cause this failure if not corrected (where it begins, not where it becomes irreversible; with several mistakes, the first).",
            format!("failure_onset_chunk is an integer from 0 to {last}, or null when the frames cannot decide (give the reason in notes); reliable_success must be null."),
        )
    };
    let sheet = if shown.len() == chunks {
        format!("The image shows {chunks} frames, labelled chunk 0 to chunk {last}, one per action chunk in temporal order ({chunks} chunks in all).")
    } else {
        format!(
            "The rollout has {chunks} chunks (0 to {last}); the image shows {} of them, evenly spaced, in temporal order, each labelled with its chunk index: {}.",
            shown.len(),
            shown.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(", ")
        )
    };
    format!(
        "Task instruction: {instruction}
Outcome (measured by the environment): {outcome}
{sheet}

{question}
Rules for this rollout: {rules}

Reply with exactly one JSON object of this form:
{template}",
        template = answer_template(chunks)
    )
}

/// The JSON Schema of an answer for a rollout of `chunks` chunks.
pub fn answer_schema(chunks: usize) -> Value {
    json!({
        "type": "object",
        "required": ANSWER_KEYS,
        "additionalProperties": false,
        "properties": {
            "failure_onset_chunk": {"type": ["integer", "null"], "minimum": 0, "maximum": chunks.saturating_sub(1)},
            "confidence": {"type": "number", "minimum": 0, "maximum": 1},
            "failure_type": {"type": ["string", "null"]},
            "notes": {"type": "string"},
            "reliable_success": {"type": ["boolean", "null"]}
        }
    })
}

/// `request.json` of one rollout: everything a VLM client needs.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Request {
    /// Always [`REQUEST_FORMAT`].
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// Rollout index (position among the episodes).
    pub rollout: usize,
    /// The episode file.
    pub episode: PathBuf,
    /// Task id or name (episode metadata).
    pub task: String,
    /// The instruction (or the task when the episode has none).
    pub instruction: String,
    /// Terminal outcome (episode metadata; labels take it from here, not from the VLM).
    pub success: bool,
    /// C.
    pub chunks: usize,
    /// The chunks on the sheet, tile by tile (all of them when C <= max tiles).
    pub shown_chunks: Vec<usize>,
    /// The contact sheet.
    pub contact_sheet: PathBuf,
    /// Where everything sits on the sheet.
    pub layout: SheetLayout,
    /// `system_prompt.txt`.
    pub system_prompt_file: PathBuf,
    /// `user_prompt.txt`.
    pub user_prompt_file: PathBuf,
    /// Where `ingest` looks for the answer first when given the prepared directory.
    pub answer_file: PathBuf,
    /// The system prompt.
    pub system_prompt: String,
    /// The user prompt.
    pub user_prompt: String,
    /// JSON Schema of the answer.
    pub response_schema: Value,
}

/// Settings of `annotate prepare`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PrepareConfig {
    /// Shorter side of every frame on the sheet.
    pub short_side: usize,
    /// Cells per row (0: `ceil(sqrt(tiles))`).
    pub columns: usize,
    /// Most tiles on a sheet (see [`shown_chunks`]; 0: no limit).
    pub max_tiles: usize,
}

impl Default for PrepareConfig {
    fn default() -> Self {
        Self {
            short_side: DEFAULT_SHORT_SIDE,
            columns: 0,
            max_tiles: DEFAULT_MAX_TILES,
        }
    }
}

/// The directory name of rollout `i`.
pub fn rollout_dir_name(i: usize) -> String {
    format!("rollout_{i:04}")
}

fn write_text(path: &Path, text: &str) -> Result<(), PrepareError> {
    std::fs::write(path, text).map_err(|source| PrepareError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// `annotate prepare`: writes the prepared directory (see the module docs) and returns
/// the requests in rollout order.
pub fn prepare(
    inputs: &[PathBuf],
    out: &Path,
    config: &PrepareConfig,
) -> Result<Vec<Request>, PrepareError> {
    if config.short_side == 0 || config.short_side > 4096 {
        return Err(PrepareError::Config(format!(
            "short side {} is outside 1..=4096",
            config.short_side
        )));
    }
    let paths = episode_paths(inputs)?;
    let mkdir = |dir: &Path| {
        std::fs::create_dir_all(dir).map_err(|source| PrepareError::Io {
            path: dir.to_path_buf(),
            source,
        })
    };
    mkdir(out)?;
    let mut requests = Vec::with_capacity(paths.len());
    for (i, path) in paths.iter().enumerate() {
        let episode = Episode::load(path)?;
        let dir = out.join(rollout_dir_name(i));
        mkdir(&dir)?;
        let shown = shown_chunks(episode.chunks, config.max_tiles);
        let (layout, image) = contact_sheet(&episode, &shown, config.short_side, config.columns);
        let sheet = dir.join("contact_sheet.png");
        write_png(&sheet, layout.width(), layout.height(), &image)?;
        let system = system_prompt().to_string();
        let user = user_prompt(
            episode.instruction_or_task(),
            episode.success,
            episode.chunks,
            &shown,
        );
        let (system_file, user_file) = (dir.join("system_prompt.txt"), dir.join("user_prompt.txt"));
        write_text(&system_file, &system)?;
        write_text(&user_file, &user)?;
        let request = Request {
            format: REQUEST_FORMAT.to_string(),
            version: 1,
            rollout: i,
            episode: path.clone(),
            task: episode.task.clone(),
            instruction: episode.instruction_or_task().to_string(),
            success: episode.success,
            chunks: episode.chunks,
            shown_chunks: shown,
            contact_sheet: sheet,
            layout,
            system_prompt_file: system_file,
            user_prompt_file: user_file,
            answer_file: dir.join("answer.json"),
            system_prompt: system,
            user_prompt: user,
            response_schema: answer_schema(episode.chunks),
        };
        let text = serde_json::to_string_pretty(&request)
            .map_err(|e| PrepareError::Config(e.to_string()))?;
        write_text(&dir.join("request.json"), &text)?;
        requests.push(request);
    }
    let manifest = json!({
        "format": MANIFEST_FORMAT,
        "version": 1,
        "rollouts": paths.len(),
        "episodes": paths,
    });
    let text =
        serde_json::to_string_pretty(&manifest).map_err(|e| PrepareError::Config(e.to_string()))?;
    write_text(&out.join("manifest.json"), &text)?;
    Ok(requests)
}

/// What `ingest` needs to know of one rollout (from its `request.json`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RolloutInfo {
    /// Rollout index.
    pub rollout: usize,
    /// C.
    pub chunks: usize,
    /// Terminal outcome from the episode's metadata.
    pub success: bool,
}

/// The validated answer of one rollout (the VLM's part of a [`RolloutLabel`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Answer {
    /// Onset chunk of a failure (`None`: a success, or a failure the frames could not decide).
    pub failure_onset_chunk: Option<usize>,
    /// Confidence in `[0, 1]`.
    pub confidence: f64,
    /// Failure category (`null` reads as empty).
    pub failure_type: String,
    /// Notes (`null` reads as empty).
    pub notes: String,
    /// Whether a success went without a substantive deviation (`None`: a failure, or a
    /// success the frames could not decide).
    pub reliable_success: Option<bool>,
}

impl Answer {
    /// The label of the rollout (outcome from `info`, not from the VLM).
    pub fn label(&self, info: &RolloutInfo) -> RolloutLabel {
        RolloutLabel {
            rollout: info.rollout,
            success: info.success,
            reliable_success: self.reliable_success,
            failure_onset_chunk: self.failure_onset_chunk,
            confidence: self.confidence,
            failure_type: self.failure_type.clone(),
            notes: self.notes.clone(),
        }
    }
}

/// The JSON text inside a VLM reply: the body of the first markdown fence (```` ```json
/// ... ``` ````) when there is one, else the trimmed reply.
pub fn extract_json(text: &str) -> &str {
    let text = text.trim();
    let Some(start) = text.find("```") else {
        return text;
    };
    let after = &text[start + 3..];
    let close = after.find("```").unwrap_or(after.len());
    let fenced = &after[..close];
    // Drop the info string ("json") when the fence opens its own line.
    let body = match fenced.find('\n') {
        Some(nl) if !fenced[..nl].contains('{') => &fenced[nl + 1..],
        _ => fenced.trim_start_matches("json"),
    };
    body.trim()
}

/// Parses a VLM reply into a validated answer: the reply as JSON, else the body of its
/// first markdown fence, else its outermost braces (prose around the object).
pub fn parse_answer(text: &str, info: &RolloutInfo) -> Result<Answer, AnswerError> {
    let plain = serde_json::from_str::<Value>(text.trim());
    let value = match plain.or_else(|_| serde_json::from_str::<Value>(extract_json(text))) {
        Ok(v) => v,
        Err(first) => {
            // Prose around the object: try the outermost braces of the whole reply.
            let braces = text.find('{').zip(text.rfind('}')).filter(|(a, b)| a < b);
            match braces.and_then(|(a, b)| serde_json::from_str::<Value>(&text[a..=b]).ok()) {
                Some(v) => v,
                None => {
                    return Err(AnswerError::NotJson {
                        rollout: info.rollout,
                        reason: first.to_string(),
                    })
                }
            }
        }
    };
    validate_answer(&value, info)
}

fn describe(value: &Value) -> String {
    let text = value.to_string();
    if text.chars().count() > 60 {
        format!("{}...", text.chars().take(60).collect::<String>())
    } else {
        text
    }
}

/// Validates an answer object against its rollout: types, ranges, and agreement with
/// the outcome (a failure's onset is in `0..C` or null, and it cannot be a reliable
/// success; a success has no onset; a null onset of a failure or null reliability of a
/// success needs its reason in `notes`). Keys outside the schema are ignored.
pub fn validate_answer(value: &Value, info: &RolloutInfo) -> Result<Answer, AnswerError> {
    let rollout = info.rollout;
    let object = value.as_object().ok_or_else(|| AnswerError::NotJson {
        rollout,
        reason: format!("found {}", describe(value)),
    })?;
    let field = |name: &'static str| {
        object.get(name).ok_or(AnswerError::MissingField {
            rollout,
            field: name,
        })
    };
    let wrong = |name: &'static str, expected: &'static str, v: &Value| AnswerError::WrongType {
        rollout,
        field: name,
        expected,
        found: describe(v),
    };
    let onset_value = field("failure_onset_chunk")?;
    let onset = match onset_value {
        Value::Null => None,
        Value::Number(n) => {
            let v: i128 = if let Some(i) = n.as_i64() {
                i as i128
            } else if let Some(u) = n.as_u64() {
                u as i128
            } else {
                return Err(wrong(
                    "failure_onset_chunk",
                    "an integer chunk index or null",
                    onset_value,
                ));
            };
            if v < 0 || v >= info.chunks as i128 {
                return Err(AnswerError::OnsetOutOfRange {
                    rollout,
                    onset: v,
                    chunks: info.chunks,
                });
            }
            Some(v as usize)
        }
        other => {
            return Err(wrong(
                "failure_onset_chunk",
                "an integer chunk index or null",
                other,
            ))
        }
    };
    let confidence_value = field("confidence")?;
    let confidence = confidence_value
        .as_f64()
        .ok_or_else(|| wrong("confidence", "a number in [0, 1]", confidence_value))?;
    if !(0.0..=1.0).contains(&confidence) {
        return Err(AnswerError::ConfidenceOutOfRange {
            rollout,
            value: confidence,
        });
    }
    let text_field = |name: &'static str| -> Result<String, AnswerError> {
        match field(name)? {
            Value::String(s) => Ok(s.clone()),
            Value::Null => Ok(String::new()),
            other => Err(wrong(name, "a string", other)),
        }
    };
    let failure_type = text_field("failure_type")?;
    let notes = text_field("notes")?;
    let reliable_value = field("reliable_success")?;
    let reliable_success = match reliable_value {
        Value::Null => None,
        other => Some(
            other
                .as_bool()
                .ok_or_else(|| wrong("reliable_success", "a boolean or null", other))?,
        ),
    };
    let unexplained = |field: &'static str| AnswerError::NullWithoutReason { rollout, field };
    match (info.success, onset) {
        (false, None) if notes.trim().is_empty() => return Err(unexplained("failure_onset_chunk")),
        (true, Some(onset)) => return Err(AnswerError::SuccessWithOnset { rollout, onset }),
        _ => {}
    }
    if !info.success && reliable_success == Some(true) {
        return Err(AnswerError::ReliableFailure { rollout });
    }
    if info.success && reliable_success.is_none() && notes.trim().is_empty() {
        return Err(unexplained("reliable_success"));
    }
    // A failure's reliability is null (an older answer's `false` reads the same).
    let reliable_success = if info.success { reliable_success } else { None };
    Ok(Answer {
        failure_onset_chunk: onset,
        confidence,
        failure_type,
        notes,
        reliable_success,
    })
}

fn read_json(path: &Path) -> Result<Value, IngestError> {
    let text = std::fs::read_to_string(path).map_err(|source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // Plain JSON first (its strings may hold fenced replies), then a fenced file.
    serde_json::from_str(&text)
        .or_else(|e| serde_json::from_str(extract_json(&text)).map_err(|_| e))
        .map_err(|e| IngestError::Invalid {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
}

/// Number of rollouts recorded in `DIR/manifest.json`.
pub fn manifest_rollouts(prepared: &Path) -> Result<usize, IngestError> {
    let path = prepared.join("manifest.json");
    let manifest = read_json(&path)?;
    let invalid = |reason: String| IngestError::Invalid {
        path: path.clone(),
        reason,
    };
    if manifest.get("format").and_then(Value::as_str) != Some(MANIFEST_FORMAT)
        || manifest.get("version").and_then(Value::as_u64) != Some(1)
    {
        return Err(invalid(format!(
            "not a prepared directory's manifest (expected format {MANIFEST_FORMAT:?} version 1)"
        )));
    }
    manifest
        .get("rollouts")
        .and_then(Value::as_u64)
        .map(|n| n as usize)
        .ok_or_else(|| invalid("field `rollouts` is not a count".into()))
}

/// Reads rollout `i`'s `request.json` in the prepared directory.
pub fn read_request(prepared: &Path, rollout: usize) -> Result<RolloutInfo, AnswerError> {
    let path = prepared
        .join(rollout_dir_name(rollout))
        .join("request.json");
    let unreadable = |reason: String| AnswerError::Unreadable {
        rollout,
        path: path.clone(),
        reason,
    };
    let text = std::fs::read_to_string(&path).map_err(|e| unreadable(e.to_string()))?;
    let value: Value = serde_json::from_str(&text).map_err(|e| unreadable(e.to_string()))?;
    let bad = |field: &'static str, reason: String| AnswerError::BadRequest {
        rollout,
        field,
        reason,
    };
    match value.get("rollout").and_then(Value::as_u64) {
        Some(r) if r as usize == rollout => {}
        other => return Err(bad("rollout", format!("is {other:?}, expected {rollout}"))),
    }
    let chunks = match value.get("chunks").and_then(Value::as_u64) {
        Some(c) if c > 0 => c as usize,
        _ => return Err(bad("chunks", "expected a positive chunk count".into())),
    };
    let success = match value.get("success") {
        Some(Value::Bool(b)) => *b,
        Some(Value::String(s)) if s == "1" => true,
        Some(Value::String(s)) if s == "0" => false,
        other => {
            return Err(AnswerError::UnknownOutcome {
                rollout,
                found: other.map_or_else(|| "missing".to_string(), describe),
            })
        }
    };
    Ok(RolloutInfo {
        rollout,
        chunks,
        success,
    })
}

/// Where the answers come from.
enum Answers {
    Dir(PathBuf),
    /// One entry per rollout (`None`: absent).
    File(PathBuf, Vec<Option<Value>>),
}

fn load_answers(path: &Path, rollouts: usize) -> Result<Answers, IngestError> {
    if path.is_dir() {
        return Ok(Answers::Dir(path.to_path_buf()));
    }
    let value = read_json(path)?;
    let entries = match value {
        Value::Array(items) => (0..rollouts).map(|i| items.get(i).cloned()).collect(),
        Value::Object(map) if rollouts == 1 && ANSWER_KEYS.iter().any(|k| map.contains_key(*k)) => {
            vec![Some(Value::Object(map))]
        }
        Value::Object(map) => (0..rollouts)
            .map(|i| {
                [i.to_string(), format!("{i:04}"), rollout_dir_name(i)]
                    .iter()
                    .find_map(|k| map.get(k).cloned())
            })
            .collect(),
        other => {
            return Err(IngestError::Invalid {
                path: path.to_path_buf(),
                reason: format!(
                    "expected an array or an object of answers, found {}",
                    describe(&other)
                ),
            })
        }
    };
    Ok(Answers::File(path.to_path_buf(), entries))
}

fn answer_of(answers: &Answers, info: &RolloutInfo) -> Result<Answer, AnswerError> {
    let rollout = info.rollout;
    match answers {
        Answers::Dir(dir) => {
            let name = rollout_dir_name(rollout);
            let candidates = [
                dir.join(&name).join("answer.json"),
                dir.join(&name).join("answer.txt"),
                dir.join(format!("{name}.json")),
                dir.join(format!("{name}.txt")),
            ];
            let Some(path) = candidates.iter().find(|p| p.is_file()) else {
                return Err(AnswerError::Missing {
                    rollout,
                    looked_for: candidates
                        .iter()
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", "),
                });
            };
            let text = std::fs::read_to_string(path).map_err(|e| AnswerError::Unreadable {
                rollout,
                path: path.clone(),
                reason: e.to_string(),
            })?;
            parse_answer(&text, info)
        }
        Answers::File(path, entries) => match entries.get(rollout).cloned().flatten() {
            Some(Value::String(text)) => parse_answer(&text, info),
            Some(value) => validate_answer(&value, info),
            None => Err(AnswerError::Missing {
                rollout,
                looked_for: format!("entry {rollout} of {}", path.display()),
            }),
        },
    }
}

/// `annotate ingest`: validates every rollout's answer against its request and builds the
/// labels (outcome from the episode's metadata); with `rollouts` (a cached rollouts file)
/// also checks the chunk counts and [`Labels::validate`]. All invalid answers are
/// reported together.
pub fn ingest(
    prepared: &Path,
    answers: &Path,
    rollouts: Option<&Path>,
) -> Result<Labels, IngestError> {
    let total = manifest_rollouts(prepared)?;
    let source = load_answers(answers, total)?;
    let mut labels = Vec::with_capacity(total);
    let mut counts = Vec::with_capacity(total);
    let mut errors = Vec::new();
    for i in 0..total {
        match read_request(prepared, i).and_then(|info| {
            answer_of(&source, &info)
                .map(|a| a.label(&info))
                .map(|l| (l, info.chunks))
        }) {
            Ok((label, chunks)) => {
                labels.push(label);
                counts.push(chunks);
            }
            Err(e) => errors.push(e),
        }
    }
    if !errors.is_empty() {
        return Err(IngestError::Answers { errors, total });
    }
    let labels = Labels::new(labels);
    if let Some(path) = rollouts {
        let set = RolloutSet::load(path)?;
        let cached = set.chunks_per_rollout();
        for (rollout, (&prepared, &cached)) in counts.iter().zip(&cached).enumerate() {
            if prepared != cached {
                return Err(IngestError::ChunkCount {
                    rollout,
                    prepared,
                    cached,
                });
            }
        }
        labels.validate(&set)?;
    }
    Ok(labels)
}

/// `failpatch annotate ...` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum AnnotateCommand {
    /// Write one contact sheet, prompt pair and request.json per rollout episode.
    Prepare(PrepareArgs),
    /// Validate the VLM's answers and write labels.json.
    Ingest(IngestArgs),
}

/// Arguments of `annotate prepare`.
#[derive(Debug, clap::Args)]
pub struct PrepareArgs {
    /// Episode files, or directories of `*.safetensors` episodes (sorted by name); their order is the rollout order.
    #[arg(long, num_args = 1.., required = true)]
    pub episodes: Vec<PathBuf>,
    /// Output directory (manifest.json, rollout_NNNN/...).
    #[arg(long)]
    pub out: PathBuf,
    /// Shorter side of every frame on the contact sheet, in pixels.
    #[arg(long, default_value_t = DEFAULT_SHORT_SIDE)]
    pub short_side: usize,
    /// Frames per row (0: ceil(sqrt(tiles))).
    #[arg(long, default_value_t = 0)]
    pub columns: usize,
    /// Most frames on a sheet: every chunk when the rollout has at most this many, else this many evenly spaced chunks (0: no limit).
    #[arg(long, default_value_t = DEFAULT_MAX_TILES)]
    pub max_tiles: usize,
}

/// Arguments of `annotate ingest`.
#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// The directory `annotate prepare` wrote.
    #[arg(long)]
    pub prepared: PathBuf,
    /// A directory of answers (rollout_NNNN/answer.json, ...) or one JSON file of them.
    #[arg(long)]
    pub answers: PathBuf,
    /// labels.json to write.
    #[arg(long)]
    pub out: PathBuf,
    /// The cached rollouts file, to validate the labels against.
    #[arg(long)]
    pub rollouts: Option<PathBuf>,
}

/// Runs one `annotate` subcommand.
pub fn run(command: AnnotateCommand) -> Result<(), Box<dyn std::error::Error>> {
    match command {
        AnnotateCommand::Prepare(args) => {
            let config = PrepareConfig {
                short_side: args.short_side,
                columns: args.columns,
                max_tiles: args.max_tiles,
            };
            let requests = prepare(&args.episodes, &args.out, &config)?;
            for r in &requests {
                println!(
                    "rollout {}: {} chunks, {}, {}",
                    r.rollout,
                    r.chunks,
                    if r.success { "success" } else { "failure" },
                    r.contact_sheet.display()
                );
            }
            Ok(())
        }
        AnnotateCommand::Ingest(args) => {
            let labels = ingest(&args.prepared, &args.answers, args.rollouts.as_deref())?;
            labels.save(&args.out)?;
            let failed = labels.rollouts.iter().filter(|l| !l.success).count();
            let reliable = labels.rollouts.iter().filter(|l| l.is_reliable()).count();
            let no_onset = labels
                .rollouts
                .iter()
                .filter(|l| l.is_failure_without_onset())
                .count();
            let undecided = labels
                .rollouts
                .iter()
                .filter(|l| l.success && l.reliable_success.is_none())
                .count();
            println!(
                "{}: {} rollouts ({failed} failed, {no_onset} of them without an onset and left out of H+ and H-; {reliable} reliable successes, {undecided} successes undecided)",
                args.out.display(),
                labels.rollouts.len()
            );
            Ok(())
        }
    }
}
