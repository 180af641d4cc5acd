//! `failpatch annotate prepare` / `ingest`: through the real binary and the library API.

use failpatch_trainer::annotate::{
    self, glyph, parse_answer, resize_rgb, scaled_size, AnswerError, Episode, RolloutInfo,
    SheetLayout, BACKGROUND, LABEL_HEIGHT, SHEET_GAP, TEXT_COLOUR,
};
use failpatch_trainer::data::{Labels, RolloutLabel, RolloutSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const CHUNKS: usize = 5;
const HEIGHT: usize = 96;
const WIDTH: usize = 128;
/// Outcome of the three generated rollouts.
const SUCCESS: [bool; 3] = [false, true, false];

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

fn colour(rollout: usize, chunk: usize) -> [u8; 3] {
    [
        (20 + 40 * chunk + 7 * rollout) as u8,
        (250 - 45 * chunk - 3 * rollout) as u8,
        (60 + 30 * rollout + 11 * chunk) as u8,
    ]
}

fn episode(rollout: usize) -> Episode {
    let mut frames = Vec::with_capacity(CHUNKS * HEIGHT * WIDTH * 3);
    for c in 0..CHUNKS {
        for _ in 0..HEIGHT * WIDTH {
            frames.extend_from_slice(&colour(rollout, c));
        }
    }
    Episode {
        task: format!("task{}", rollout % 2),
        success: SUCCESS[rollout],
        // Rollout 1 has no instruction: the task stands in.
        instruction: (rollout != 1).then(|| format!("put the block {rollout} in the bowl")),
        chunks: CHUNKS,
        height: HEIGHT,
        width: WIDTH,
        frames,
    }
}

/// Writes the three episodes to `dir/episodes/` and returns that directory.
fn write_episodes(dir: &Path) -> PathBuf {
    let episodes = dir.join("episodes");
    std::fs::create_dir_all(&episodes).unwrap();
    for r in 0..3 {
        episode(r)
            .save(&episodes.join(format!("ep_{r:03}.safetensors")))
            .unwrap();
    }
    episodes
}

fn prepare(dir: &Path) -> PathBuf {
    let episodes = write_episodes(dir);
    let out = dir.join("prepared");
    let output = run(&[
        "annotate",
        "prepare",
        "--episodes",
        episodes.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        output.status.success(),
        "prepare failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    out
}

fn decode_png(path: &Path) -> (png::OutputInfo, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap();
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info, buf)
}

fn pixel(image: &[u8], width: usize, x: usize, y: usize) -> [u8; 3] {
    let i = (y * width + x) * 3;
    [image[i], image[i + 1], image[i + 2]]
}

#[test]
fn prepare_writes_a_labelled_contact_sheet_per_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let out = prepare(dir.path());
    // 96 x 128 -> shorter side 224: 224 x 299; C = 5 -> 3 columns, 2 rows.
    let (frame_h, frame_w) = (224, 299);
    let expected_width = 8 + 3 * (frame_w + 8);
    let expected_height = 8 + 2 * (32 + frame_h + 8);
    assert_eq!((expected_width, expected_height), (929, 536));
    #[allow(clippy::needless_range_loop)] // r is also the rollout index in paths
    for r in 0..3 {
        let rdir = out.join(format!("rollout_{r:04}"));
        let (info, image) = decode_png(&rdir.join("contact_sheet.png"));
        assert_eq!(
            (info.width as usize, info.height as usize),
            (expected_width, expected_height)
        );
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        for c in 0..CHUNKS {
            let (x0, y0) = (
                8 + (c % 3) * (frame_w + 8),
                8 + (c / 3) * (32 + frame_h + 8) + 32,
            );
            // The whole frame region holds the source colour (uniform frames resize exactly).
            for y in y0..y0 + frame_h {
                for x in x0..x0 + frame_w {
                    assert_eq!(
                        pixel(&image, expected_width, x, y),
                        colour(r, c),
                        "rollout {r} chunk {c} at ({x}, {y})"
                    );
                }
            }
            // Just outside the frame: background.
            assert_eq!(pixel(&image, expected_width, x0 - 1, y0), BACKGROUND);
            assert_eq!(pixel(&image, expected_width, x0 + frame_w, y0), BACKGROUND);
            assert_eq!(pixel(&image, expected_width, x0, y0 + frame_h), BACKGROUND);
            // The label strip above holds exactly the pixels of "chunk c" (3 x 3 per font pixel).
            let ink: usize = format!("chunk {c}")
                .chars()
                .map(|ch| {
                    glyph(ch)
                        .unwrap()
                        .iter()
                        .map(|row| row.count_ones() as usize)
                        .sum::<usize>()
                })
                .sum();
            let mut white = 0;
            for y in y0 - 32..y0 {
                for x in x0..x0 + frame_w {
                    let p = pixel(&image, expected_width, x, y);
                    assert!(
                        p == TEXT_COLOUR || p == BACKGROUND,
                        "label strip pixel {p:?}"
                    );
                    white += (p == TEXT_COLOUR) as usize;
                }
            }
            assert_eq!(white, ink * 9, "rollout {r} label of chunk {c}");
        }
        // The sixth cell is empty.
        let (x5, y5) = (8 + 2 * (frame_w + 8), 8 + (32 + frame_h + 8) + 32);
        assert_eq!(
            pixel(&image, expected_width, x5 + 100, y5 + 100),
            BACKGROUND
        );

        let system = std::fs::read_to_string(rdir.join("system_prompt.txt")).unwrap();
        let user = std::fs::read_to_string(rdir.join("user_prompt.txt")).unwrap();
        for key in annotate::ANSWER_KEYS {
            assert!(
                user.contains(&format!("\"{key}\"")),
                "user prompt lacks {key}"
            );
            assert!(system.contains(key), "system prompt lacks {key}");
        }
        assert!(
            user.contains("The image shows 5 frames, labelled chunk 0 to chunk 4"),
            "{user}"
        );
        assert!(user.contains("integer from 0 to 4"));
        // The protocol's points, in our words.
        for needle in [
            "expert analyst of robot manipulation",
            "ordered contact sheet",
            "head-camera frame per chunk",
            "0-based chunk index",
            "task instruction and the terminal outcome",
            "earliest chunk at which a visible",
            "actionable mistake or wrong commitment",
            "not the later moment at which it can no longer be undone",
            "mark the first one",
            "no failed or repeated grasp, no collision, no incorrect placement",
            "no wrong object, no prolonged stall and no retry",
            "jitter or hesitation that does not disrupt progress",
            "set that field to null and say why in notes",
        ] {
            assert!(system.contains(needle), "system prompt lacks {needle:?}");
        }
        if SUCCESS[r] {
            assert!(user.contains("failure_onset_chunk must be null; failure_type must be null"));
        } else {
            assert!(user.contains("reliable_success must be null"));
        }
        if SUCCESS[r] {
            assert!(user.contains("Outcome (measured by the environment): SUCCESS"));
            assert!(
                user.contains("Task instruction: task1"),
                "the task stands in for a missing instruction"
            );
        } else {
            assert!(user.contains("Outcome (measured by the environment): FAILURE"));
            assert!(user.contains(&format!("Task instruction: put the block {r} in the bowl")));
        }

        let request: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(rdir.join("request.json")).unwrap())
                .unwrap();
        assert_eq!(request["rollout"], r);
        assert_eq!(request["chunks"], CHUNKS);
        assert_eq!(request["success"], SUCCESS[r]);
        assert_eq!(request["task"], format!("task{}", r % 2));
        assert_eq!(request["user_prompt"], user.as_str());
        assert_eq!(request["system_prompt"], system.as_str());
        assert!(Path::new(request["contact_sheet"].as_str().unwrap()).is_file());
        assert_eq!(
            request["response_schema"]["required"],
            serde_json::json!(annotate::ANSWER_KEYS)
        );
        assert_eq!(
            request["response_schema"]["properties"]["failure_onset_chunk"]["maximum"],
            4
        );
        assert_eq!(request["layout"]["columns"], 3);
        assert_eq!(request["shown_chunks"], serde_json::json!([0, 1, 2, 3, 4]));
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["rollouts"], 3);
    assert_eq!(manifest["format"], "failpatch-annotate");
}

#[test]
fn resizing_and_layout() {
    assert_eq!(scaled_size(96, 128, 224), (224, 299));
    assert_eq!(scaled_size(128, 96, 224), (299, 224));
    assert_eq!(scaled_size(448, 448, 224), (224, 224));
    // Area filter: 4 x 4 -> 2 x 2 averages 2 x 2 blocks.
    let mut src = Vec::new();
    for y in 0..4 {
        for x in 0..4 {
            let v = (10 * x + 40 * y) as u8;
            src.extend_from_slice(&[v, 255 - v, 7]);
        }
    }
    let out = resize_rgb(&src, 4, 4, 2, 2);
    // Block (0,0): values 0, 10, 40, 50 -> mean 25; block (1,0): 20,30,60,70 -> 45; etc.
    assert_eq!(out, vec![25, 230, 7, 45, 210, 7, 105, 150, 7, 125, 130, 7]);
    // Bilinear with pixel-centre alignment: [0, 255] -> 4 pixels.
    let out = resize_rgb(&[0, 0, 0, 255, 255, 255], 1, 2, 1, 4);
    assert_eq!(
        out.iter().step_by(3).copied().collect::<Vec<_>>(),
        vec![0, 64, 191, 255]
    );
    let layout = SheetLayout::new(5, 224, 299, 0);
    assert_eq!(
        (layout.columns, layout.rows, layout.width(), layout.height()),
        (3, 2, 929, 536)
    );
    assert_eq!(
        layout.frame_origin(4),
        (
            SHEET_GAP + 299 + SHEET_GAP,
            2 * SHEET_GAP + 224 + 2 * LABEL_HEIGHT
        )
    );
    assert_eq!(
        SheetLayout::new(5, 10, 10, 8).columns,
        5,
        "never more columns than frames"
    );
}

fn good_answer(r: usize) -> serde_json::Value {
    match r {
        0 => {
            serde_json::json!({"failure_onset_chunk": 2, "confidence": 0.8, "failure_type": "missed_grasp", "notes": "gripper closes beside the block", "reliable_success": null})
        }
        1 => {
            serde_json::json!({"failure_onset_chunk": null, "confidence": 0.9, "failure_type": null, "notes": "clean", "reliable_success": true})
        }
        // An older answer's `false` for a failure reads as null.
        _ => {
            serde_json::json!({"failure_onset_chunk": 0, "confidence": 1, "failure_type": "collision", "notes": "hits the bowl", "reliable_success": false})
        }
    }
}

fn expected_labels() -> Labels {
    Labels::new(vec![
        RolloutLabel {
            rollout: 0,
            success: false,
            reliable_success: None,
            failure_onset_chunk: Some(2),
            confidence: 0.8,
            failure_type: "missed_grasp".into(),
            notes: "gripper closes beside the block".into(),
        },
        RolloutLabel {
            rollout: 1,
            success: true,
            reliable_success: Some(true),
            failure_onset_chunk: None,
            confidence: 0.9,
            failure_type: String::new(),
            notes: "clean".into(),
        },
        RolloutLabel {
            rollout: 2,
            success: false,
            reliable_success: None,
            failure_onset_chunk: Some(0),
            confidence: 1.0,
            failure_type: "collision".into(),
            notes: "hits the bowl".into(),
        },
    ])
}

/// Writes good answers in the three accepted shapes (fenced, plain, prose around).
fn write_good_answers(dir: &Path) {
    std::fs::create_dir_all(dir.join("rollout_0000")).unwrap();
    std::fs::create_dir_all(dir.join("rollout_0001")).unwrap();
    let fenced = format!(
        "```json\n{}\n```\n",
        serde_json::to_string_pretty(&good_answer(0)).unwrap()
    );
    std::fs::write(dir.join("rollout_0000/answer.json"), fenced).unwrap();
    std::fs::write(
        dir.join("rollout_0001/answer.json"),
        good_answer(1).to_string(),
    )
    .unwrap();
    let prose = format!(
        "Here is my assessment:\n{}\nThe failure is clear.",
        good_answer(2)
    );
    std::fs::write(dir.join("rollout_0002.txt"), prose).unwrap();
}

fn rollouts_file(dir: &Path, success: [bool; 3]) -> PathBuf {
    let (h, d) = (2, 4);
    let mut set = RolloutSet {
        horizon: h,
        hidden_dim: d,
        hidden: Vec::new(),
        chunk_rollout: Vec::new(),
        chunk_index: Vec::new(),
        rollout_task: vec![0, 1, 0],
        rollout_success: success.to_vec(),
    };
    for r in 0..3 {
        for c in 0..CHUNKS {
            set.hidden
                .extend((0..h * d).map(|k| (r * 100 + c * 10 + k) as f32));
            set.chunk_rollout.push(r);
            set.chunk_index.push(c);
        }
    }
    let path = dir.join("rollouts.safetensors");
    set.save(&path).unwrap();
    path
}

#[test]
fn ingest_of_good_answers_writes_the_expected_labels() {
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(dir.path());
    let answers = dir.path().join("answers");
    write_good_answers(&answers);
    let labels_path = dir.path().join("labels.json");
    let rollouts = rollouts_file(dir.path(), SUCCESS);
    let output = run(&[
        "annotate",
        "ingest",
        "--prepared",
        prepared.to_str().unwrap(),
        "--answers",
        answers.to_str().unwrap(),
        "--out",
        labels_path.to_str().unwrap(),
        "--rollouts",
        rollouts.to_str().unwrap(),
    ]);
    assert!(
        output.status.success(),
        "ingest failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert_eq!(Labels::load(&labels_path).unwrap(), expected_labels());

    // Library API, answers as one JSON file: an array (one raw reply as a string) ...
    let array = serde_json::json!([
        good_answer(0),
        format!("```\n{}\n```", good_answer(1)),
        good_answer(2)
    ]);
    let file = dir.path().join("answers.json");
    std::fs::write(&file, array.to_string()).unwrap();
    assert_eq!(
        annotate::ingest(&prepared, &file, Some(&rollouts)).unwrap(),
        expected_labels()
    );
    // ... or an object keyed by rollout; answers next to the requests also work.
    let keyed = serde_json::json!({"0": good_answer(0), "rollout_0001": good_answer(1), "0002": good_answer(2)});
    std::fs::write(&file, keyed.to_string()).unwrap();
    assert_eq!(
        annotate::ingest(&prepared, &file, None).unwrap(),
        expected_labels()
    );
    for r in 0..3 {
        std::fs::write(
            prepared.join(format!("rollout_{r:04}/answer.json")),
            good_answer(r).to_string(),
        )
        .unwrap();
    }
    assert_eq!(
        annotate::ingest(&prepared, &prepared, None).unwrap(),
        expected_labels()
    );
}

#[test]
fn each_malformed_answer_fails_naming_the_rollout_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(dir.path());
    let set = |r: usize, key: &str, value: serde_json::Value| {
        let mut a = good_answer(r);
        a[key] = value;
        (r, a.to_string())
    };
    let without = |r: usize, key: &str| {
        let mut a = good_answer(r);
        a.as_object_mut().unwrap().remove(key);
        (r, a.to_string())
    };
    use serde_json::json;
    let cases: Vec<((usize, String), &[&str])> = vec![
        (
            {
                let mut a = good_answer(0);
                a["failure_onset_chunk"] = json!(null);
                a["notes"] = json!(" ");
                (0, a.to_string())
            },
            &["rollout 0", "`failure_onset_chunk` is null", "no reason"],
        ),
        (
            {
                let mut a = good_answer(1);
                a["reliable_success"] = json!(null);
                a["notes"] = json!("");
                (1, a.to_string())
            },
            &["rollout 1", "`reliable_success` is null", "no reason"],
        ),
        (
            set(1, "failure_onset_chunk", json!(3)),
            &["rollout 1", "`failure_onset_chunk`", "succeeded"],
        ),
        (
            set(2, "failure_onset_chunk", json!(5)),
            &["rollout 2", "`failure_onset_chunk` is 5", "0..5"],
        ),
        (
            set(2, "failure_onset_chunk", json!(-1)),
            &["rollout 2", "`failure_onset_chunk` is -1"],
        ),
        (
            set(0, "failure_onset_chunk", json!("2")),
            &["rollout 0", "`failure_onset_chunk`", "expected an integer"],
        ),
        (
            set(0, "failure_onset_chunk", json!(1.5)),
            &["rollout 0", "`failure_onset_chunk`", "expected an integer"],
        ),
        (
            set(1, "confidence", json!(1.5)),
            &["rollout 1", "`confidence` is 1.5", "[0, 1]"],
        ),
        (
            set(1, "confidence", json!("high")),
            &["rollout 1", "`confidence`", "expected a number"],
        ),
        (
            set(0, "reliable_success", json!("no")),
            &["rollout 0", "`reliable_success`", "expected a boolean"],
        ),
        (
            set(2, "reliable_success", json!(true)),
            &["rollout 2", "`reliable_success`", "failed"],
        ),
        (
            set(1, "notes", json!(3)),
            &["rollout 1", "`notes`", "expected a string"],
        ),
        (without(1, "notes"), &["rollout 1", "`notes` is missing"]),
        (
            without(0, "failure_onset_chunk"),
            &["rollout 0", "`failure_onset_chunk` is missing"],
        ),
        (
            without(2, "confidence"),
            &["rollout 2", "`confidence` is missing"],
        ),
        (
            (2, "I could not decide.".to_string()),
            &["rollout 2", "not a JSON object"],
        ),
        (
            (1, "[1, 2]".to_string()),
            &["rollout 1", "not a JSON object"],
        ),
    ];
    for (k, ((rollout, text), needles)) in cases.iter().enumerate() {
        let answers = dir.path().join(format!("answers_{k}"));
        for r in 0..3 {
            std::fs::create_dir_all(answers.join(format!("rollout_{r:04}"))).unwrap();
            let body = if r == *rollout {
                text.clone()
            } else {
                good_answer(r).to_string()
            };
            std::fs::write(answers.join(format!("rollout_{r:04}/answer.json")), body).unwrap();
        }
        let out = dir.path().join(format!("labels_{k}.json"));
        let output = run(&[
            "annotate",
            "ingest",
            "--prepared",
            prepared.to_str().unwrap(),
            "--answers",
            answers.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "case {k} ({text}) was accepted");
        assert!(!out.exists(), "case {k}: no labels.json is written");
        for needle in *needles {
            assert!(
                stderr.contains(needle),
                "case {k}: {needle:?} not in {stderr:?}"
            );
        }
        assert!(
            stderr.contains("1 of 3 answers are invalid"),
            "case {k}: {stderr}"
        );
    }

    // A missing answer.
    let answers = dir.path().join("answers_missing");
    write_good_answers(&answers);
    std::fs::remove_file(answers.join("rollout_0002.txt")).unwrap();
    let output = run(&[
        "annotate",
        "ingest",
        "--prepared",
        prepared.to_str().unwrap(),
        "--answers",
        answers.to_str().unwrap(),
        "--out",
        dir.path().join("l.json").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("rollout 2: no answer found"));

    // An unknown outcome in a request.
    let answers = dir.path().join("answers_good");
    write_good_answers(&answers);
    let request = prepared.join("rollout_0001/request.json");
    let mut value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&request).unwrap()).unwrap();
    let original = value.clone();
    value["success"] = json!("maybe");
    std::fs::write(&request, value.to_string()).unwrap();
    let output = run(&[
        "annotate",
        "ingest",
        "--prepared",
        prepared.to_str().unwrap(),
        "--answers",
        answers.to_str().unwrap(),
        "--out",
        dir.path().join("l.json").to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("rollout 1: field `success`") && stderr.contains("unknown outcome"),
        "{stderr}"
    );
    std::fs::write(&request, original.to_string()).unwrap();

    // The cached rollouts disagree on rollout 1's outcome: Labels::validate names it.
    let rollouts = rollouts_file(dir.path(), [false, false, false]);
    let output = run(&[
        "annotate",
        "ingest",
        "--prepared",
        prepared.to_str().unwrap(),
        "--answers",
        answers.to_str().unwrap(),
        "--out",
        dir.path().join("l.json").to_str().unwrap(),
        "--rollouts",
        rollouts.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("rollout 1") && stderr.contains("success"),
        "{stderr}"
    );
}

#[test]
fn answer_validation_returns_typed_errors() {
    let failed = RolloutInfo {
        rollout: 7,
        chunks: 5,
        success: false,
    };
    let good = r#"{"failure_onset_chunk": 4, "confidence": 0.5, "failure_type": null, "notes": "", "reliable_success": false, "extra": 1}"#;
    let answer = parse_answer(good, &failed).unwrap();
    assert_eq!(answer.failure_onset_chunk, Some(4));
    assert_eq!(answer.failure_type, "", "null reads as empty");
    assert_eq!(
        parse_answer(&good.replace(": 4,", ": 5,"), &failed),
        Err(AnswerError::OnsetOutOfRange {
            rollout: 7,
            onset: 5,
            chunks: 5
        })
    );
    // A failure the frames cannot place: null onset with its reason is kept.
    let undecided = r#"{"failure_onset_chunk": null, "confidence": 0.3, "failure_type": null, "notes": "the gripper is occluded in every frame", "reliable_success": null}"#;
    let answer = parse_answer(undecided, &failed).unwrap();
    assert_eq!(
        (answer.failure_onset_chunk, answer.reliable_success),
        (None, None)
    );
    assert_eq!(
        parse_answer(
            &undecided.replace("the gripper is occluded in every frame", ""),
            &failed
        ),
        Err(AnswerError::NullWithoutReason {
            rollout: 7,
            field: "failure_onset_chunk"
        })
    );
    let success = RolloutInfo {
        success: true,
        ..failed
    };
    assert_eq!(
        parse_answer(good, &success),
        Err(AnswerError::SuccessWithOnset {
            rollout: 7,
            onset: 4
        })
    );
    assert_eq!(
        parse_answer(&good.replace("0.5", "-0.1"), &failed),
        Err(AnswerError::ConfidenceOutOfRange {
            rollout: 7,
            value: -0.1
        })
    );
    assert!(matches!(
        parse_answer(&good.replace("false", "0"), &failed),
        Err(AnswerError::WrongType {
            rollout: 7,
            field: "reliable_success",
            ..
        })
    ));
    assert_eq!(
        parse_answer(r#"{"confidence": 1}"#, &failed),
        Err(AnswerError::MissingField {
            rollout: 7,
            field: "failure_onset_chunk"
        })
    );
    assert_eq!(
        annotate::extract_json("```json\n{\"a\": 1}\n```"),
        "{\"a\": 1}"
    );
    assert_eq!(
        annotate::extract_json("```json {\"a\": 1}```"),
        "{\"a\": 1}"
    );
    assert_eq!(annotate::extract_json("  {\"a\": 1} "), "{\"a\": 1}");
}

#[test]
fn prepare_rejects_bad_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    let mut e = episode(0);
    e.save(&path).unwrap();
    // Rewrite the outcome as "2" through a raw safetensors file.
    let frames = std::mem::take(&mut e.frames);
    let view = safetensors::tensor::TensorView::new(
        safetensors::Dtype::U8,
        vec![CHUNKS, HEIGHT, WIDTH, 3],
        &frames,
    )
    .unwrap();
    let meta = std::collections::HashMap::from([
        ("task".to_string(), "t".to_string()),
        ("success".to_string(), "2".to_string()),
    ]);
    safetensors::serialize_to_file([("frames", view.clone())], Some(meta), &path).unwrap();
    let output = run(&[
        "annotate",
        "prepare",
        "--episodes",
        path.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("bad.safetensors") && stderr.contains("unknown outcome"),
        "{stderr}"
    );

    let meta = std::collections::HashMap::from([("success".to_string(), "1".to_string())]);
    safetensors::serialize_to_file([("frames", view)], Some(meta), &path).unwrap();
    assert!(matches!(
        Episode::load(&path),
        Err(annotate::EpisodeError::MissingMetadata { key: "task", .. })
    ));
    let gray =
        safetensors::tensor::TensorView::new(safetensors::Dtype::U8, vec![2, 4, 4], &frames[..32])
            .unwrap();
    let meta = std::collections::HashMap::from([
        ("task".to_string(), "t".to_string()),
        ("success".to_string(), "1".to_string()),
    ]);
    safetensors::serialize_to_file([("frames", gray)], Some(meta), &path).unwrap();
    let err = Episode::load(&path).unwrap_err().to_string();
    assert!(err.contains("expected U8 [C, h, w, 3]"), "{err}");
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let output = run(&[
        "annotate",
        "prepare",
        "--episodes",
        empty.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("no episode"));
}

#[test]
fn long_rollouts_show_evenly_spaced_chunks_labelled_with_their_index() {
    use failpatch_trainer::annotate::{shown_chunks, user_prompt, DEFAULT_MAX_TILES};
    assert_eq!(DEFAULT_MAX_TILES, 24);
    assert_eq!(shown_chunks(24, 24), (0..24).collect::<Vec<_>>());
    let shown = shown_chunks(47, 24);
    assert_eq!(shown.len(), 24);
    assert_eq!((shown[0], shown[1], shown[23]), (0, 2, 46));
    assert!(shown.windows(2).all(|w| w[0] < w[1]));
    let user = user_prompt("stack the cups", false, 47, &shown);
    assert!(
        user.contains("The rollout has 47 chunks (0 to 46); the image shows 24 of them"),
        "{user}"
    );
    assert!(user.contains("integer from 0 to 46"));
    // The sheet draws the chunk index, not the tile position.
    let episode = Episode {
        task: "t".into(),
        success: false,
        instruction: None,
        chunks: 30,
        height: 4,
        width: 4,
        frames: (0..30).flat_map(|c| vec![c as u8 * 8; 48]).collect(),
    };
    let shown = shown_chunks(30, 24);
    let (layout, image) = annotate::contact_sheet(&episode, &shown, 8, 0);
    assert_eq!((layout.chunks, layout.columns), (24, 5));
    let (x, y) = layout.frame_origin(23);
    assert_eq!(pixel(&image, layout.width(), x, y), [29 * 8; 3]);
}
