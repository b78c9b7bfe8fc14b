//! The Megamind table: a real clip with MediaPipe landmarks for every
//! frame, run through the ICT face as landmark frames and as image tracks.
//! The table is a list of cases ([`cases`]) run by one driver
//! ([`megamind`]); an image-track case with head pose removed also gives a
//! per-point drift note.

use super::ict::Ict;
use super::{ICT_FEATURES, ms, percentile};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;
use visage::engine::deform::{Attachment, DeformOptions, Settled};
use visage::engine::geom::{norm, sub};
use visage::engine::landmarks::{self, MEDIAPIPE_FEATURES, MEDIAPIPE_POINTS};
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, HeadPoseMode, Measurement, Rig, RigConfig, Stream,
};
use visage::track::{CorrectionParams, GrayImage, Tracker};

/// One row of the table.
#[derive(Debug, Clone)]
enum Case {
    /// MediaPipe's landmarks as frames: all 478 (`dense`) or the 16
    /// features, with depth or X–Y only, One-Euro smoothed or not.
    Landmarks(LandmarkCase),
    /// The clip's frame images through an image track of the 16 features
    /// (or every landmark: `dense`), with one drift correction.
    Track {
        dense: bool,
        mode: HeadPoseMode,
        correction: Option<CorrectionParams>,
    },
}

/// A landmark row: MediaPipe's landmarks as frames, all 478 (`dense`) or the
/// 16 features, with depth or X–Y only, One-Euro smoothed or not.
#[derive(Debug, Clone, Copy)]
struct LandmarkCase {
    label: &'static str,
    dense: bool,
    depth: bool,
    smoothing: bool,
    mode: HeadPoseMode,
    /// Also measure how far the answers are from the fixed point.
    exactness: bool,
}

/// The table's rows, in order.
fn cases() -> Vec<Case> {
    use HeadPoseMode::{Ignore, Remove};
    let lm = |label, dense, depth, smoothing, mode| {
        Case::Landmarks(LandmarkCase {
            label,
            dense,
            depth,
            smoothing,
            mode,
            exactness: false,
        })
    };
    let exact = |mut case: Case| {
        if let Case::Landmarks(LandmarkCase { exactness, .. }) = &mut case {
            *exactness = true;
        }
        case
    };
    let mut out = vec![
        exact(lm("478 landmarks, 3D", true, true, false, Remove)),
        lm(
            "478 landmarks, 3D, One-Euro (recommended settings)",
            true,
            true,
            true,
            Remove,
        ),
        lm("478 landmarks, X–Y", true, false, false, Remove),
        exact(lm("16 features, X–Y", false, false, false, Remove)),
        lm("16 features, X–Y", false, false, false, Ignore),
        lm("478 landmarks, X–Y", true, false, false, Ignore),
    ];
    let all = super::corrections();
    let track = |dense, mode, corrections: &[Option<CorrectionParams>]| {
        corrections
            .iter()
            .map(move |&correction| Case::Track {
                dense,
                mode,
                correction,
            })
            .collect::<Vec<_>>()
    };
    out.extend(track(false, Remove, &all));
    out.extend(track(true, Remove, &all[2..]));
    out.extend(track(false, Ignore, &all[3..]));
    out
}

/// The clip: landmarks per frame, the reference frame and its shot, the
/// frame images, and the automatic correspondence on the ICT face.
pub(super) struct Clip {
    pub(super) lms: Vec<Option<Vec<[f64; 3]>>>,
    pub(super) first: usize,
    pub(super) shot_end: usize,
    pub(super) reference: Vec<[f64; 3]>,
    pub(super) images: Vec<PathBuf>,
    pub(super) corr: landmarks::Correspondence,
}

impl Clip {
    pub(super) fn load(data: &Path, ict: &Ict) -> Result<Clip, String> {
        let dir = data.join("video").join("megamind");
        let lms = megamind_landmarks(&dir)?;
        let first = lms.iter().position(Option::is_some).ok_or("no landmarks")?;
        // the clip has scene cuts (frames 98, 154, 200: another character,
        // then the first again from another camera); MediaPipe finds no face
        // at the first two, so the reference's shot ends at the next frame
        // without one
        let shot_end = (first + 1..lms.len())
            .find(|&n| lms[n].is_none())
            .unwrap_or(lms.len());
        let reference = lms[first].clone().ok_or("no landmarks")?;
        let corr = landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES)
            .map_err(|e| e.to_string())?;
        let frames_dir = dir.join("frames");
        let images = (0..lms.len())
            .map(|i| frames_dir.join(format!("{i:03}.jpg")))
            .collect();
        Ok(Clip {
            lms,
            first,
            shot_end,
            reference,
            images,
            corr,
        })
    }

    /// The attachments of the 16 features, or of every landmark.
    pub(super) fn attachments(&self, dense: bool) -> Vec<Option<Attachment>> {
        if dense {
            self.corr.attachments.clone()
        } else {
            ICT_FEATURES
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect()
        }
    }
}

/// The ids of the points a case uses among MediaPipe's landmarks.
pub(super) fn point_ids(dense: bool) -> Vec<usize> {
    if dense {
        (0..MEDIAPIPE_POINTS).collect()
    } else {
        MEDIAPIPE_FEATURES.to_vec()
    }
}

/// The real clip: MediaPipe landmarks (478, 3D or X–Y) and the 16 features
/// (from the landmarks), with head pose removed or ignored; then image
/// tracks of the same clip.
pub(super) fn megamind(data: &Path, ict: &Ict) -> Result<String, String> {
    let clip = Clip::load(data, ict)?;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nMegamind clip ({} frames, 720×528, MediaPipe landmarks; reference = frame {}) on the ICT face\n",
        clip.lms.len(),
        clip.first
    );
    let _ = writeln!(
        s,
        "| input | head pose | yaw range ° | pitch range ° | roll range ° | largest displacement median / p95 / max (mesh units) | jitter (mean per-frame change of the displacements) | frames implausible / pose held | ms per frame median | solves per frame mean (unconverged frames; stalled) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---:|---:|---:|---:|");
    let have_images = clip.images.iter().all(|p| p.exists());
    let mut notes = String::new();
    // VISAGE_BENCH_QUICK: the landmark rows only (no image or detection tracks)
    let quick = std::env::var("VISAGE_BENCH_QUICK").is_ok();
    for case in cases() {
        match case {
            Case::Landmarks(case) => {
                let (row, note) = landmark_case(ict, &clip, &case)?;
                s.push_str(&row);
                notes.push_str(&note);
            }
            Case::Track {
                dense,
                mode,
                correction,
            } if have_images && !quick => {
                let (row, note) = track_case(ict, &clip, dense, mode, correction.as_ref())?;
                s.push_str(&row);
                notes.push_str(&note);
            }
            Case::Track { .. } => {}
        }
    }
    if have_images && !quick {
        for dense in [false, true] {
            s.push_str(&detection_case(ict, &clip, dense)?);
        }
    }
    s.push_str(&notes);
    let _ = writeln!(
        s,
        "\nThe detection rows run the frame images through a detection track (`{{\"method\": \"landmarks\"}}`, the default for a session without reference points): the face models in video mode on every frame, the track's first frame with a face as its neutral, head pose removed; frames without a face hold the last mesh and are not counted in the figures. The landmark rows cover the whole clip (MediaPipe detects every frame); the image-track rows cover the reference's shot (frames {}–{}), since a track from one reference image cannot follow the clip's other shots. For scale: the largest real ICT expression displacement in the set is about 1.4 mesh units; the face is about 47 units across.",
        clip.first + 1,
        clip.shot_end - 1
    );
    Ok(s)
}

/// A landmark case's row: every frame of the clip through one stream.
fn landmark_case(ict: &Ict, clip: &Clip, case: &LandmarkCase) -> Result<(String, String), String> {
    let LandmarkCase {
        label,
        dense,
        depth,
        smoothing,
        mode,
        exactness,
    } = *case;
    let ids = point_ids(dense);
    let pick = |lm: &[[f64; 3]]| -> Vec<Option<Vec<f64>>> {
        ids.iter()
            .map(|&i| {
                let p = lm[i];
                Some(if depth { p.to_vec() } else { vec![p[0], p[1]] })
            })
            .collect()
    };
    let build = |options| {
        megamind_rig(
            ict,
            "landmarks",
            clip.attachments(dense),
            pick(&clip.reference),
            dense,
            mode,
            options,
        )
    };
    let rig = build(DeformOptions::default())?;
    let mut exact = if exactness {
        Some(Exactness::new(build(Exactness::options())?))
    } else {
        None
    };
    let mut stream = Stream::default();
    let mut stats = ClipStats::default();
    for (k, lm) in clip.lms.iter().flatten().enumerate() {
        let pts = pick(lm);
        let m = if depth {
            Measurement::Points3d(
                pts.iter()
                    .map(|p| p.as_ref().map(|p| [p[0], p[1], p[2]]))
                    .collect(),
            )
        } else {
            Measurement::Points2d(
                pts.iter()
                    .map(|p| p.as_ref().map(|p| [p[0], p[1]]))
                    .collect(),
            )
        };
        let t = Instant::now();
        let mut input = FrameInput::new(m);
        input.warm_start = std::env::var("VISAGE_BENCH_COLD").is_err();
        if smoothing {
            input.smoothing = Some(Some(visage::engine::smoothing::OneEuro::default()));
        }
        if let Ok(out) = rig.run(&input, &mut stream) {
            stats.add(&out, ms(t));
            if let Some(e) = exact.as_mut()
                && k % e.every == 0
            {
                e.add(&out, rig.session.tolerance());
            }
        }
    }
    let note = exact.map_or(String::new(), |e| e.note(label, mode, &rig));
    Ok((stats.row(label, mode), note))
}

/// How far a clip's answers are from the fixed point: every
/// [`Exactness::every_from_env`]-th frame the stream answered as converged, against
/// a 1e-9 solve of the same displacements and missing points, once from
/// rest and once from the answer itself (the fixed point the answer is
/// near). Distances are largest vertex distances in tolerances.
struct Exactness {
    tight: Rig,
    /// Every how many frames an answer is checked ([`Exactness::every_from_env`]).
    every: usize,
    ws: visage::engine::deform::Workspace,
    frames: usize,
    from_rest: f64,
    from_answer: f64,
    /// Answers more than one tolerance from the fixed point they are near.
    over: usize,
    /// Answers within the tolerance of a fixed point other than the one a
    /// cold start reaches.
    elsewhere: usize,
    /// Frames whose 1e-9 solve did not settle (not counted).
    unsettled: usize,
    /// Checked frames that settled as stalled (counted apart: their promise
    /// is the stall tolerance).
    stalled: usize,
    /// Their largest distance from the fixed point they are near, tolerances.
    stalled_from_answer: f64,
}

impl Exactness {
    /// Every how many frames an answer is checked: 5, or
    /// `VISAGE_BENCH_EXACT_EVERY` (1 checks every frame).
    fn every_from_env() -> usize {
        std::env::var("VISAGE_BENCH_EXACT_EVERY")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&n| n > 0)
            .unwrap_or(5)
    }

    fn options() -> DeformOptions {
        DeformOptions {
            tolerance: 1e-9,
            max_iterations: 1000,
            ..DeformOptions::default()
        }
    }

    fn new(tight: Rig) -> Exactness {
        Exactness {
            tight,
            every: Self::every_from_env(),
            ws: visage::engine::deform::Workspace::default(),
            frames: 0,
            from_rest: 0.0,
            from_answer: 0.0,
            over: 0,
            elsewhere: 0,
            unsettled: 0,
            stalled: 0,
            stalled_from_answer: 0.0,
        }
    }

    fn add(&mut self, out: &visage::engine::pipeline::RigFrame, tolerance: f64) {
        let stalled = out.frame.stats.settled == Settled::Stalled;
        if !(out.frame.stats.settled == Settled::FixedPoint || stalled) {
            return;
        }
        let session = &self.tight.session;
        let mut distance = |warm| {
            session
                .solve_masked(&out.displacements, Some(&out.measured), warm, &mut self.ws)
                .ok()
                .filter(|f| f.stats.converged)
                .map(|f| super::max_distance(&out.frame.positions, &f.positions) / tolerance)
        };
        let (Some(rest), Some(answer)) = (distance(None), distance(Some(&out.frame.warm))) else {
            self.unsettled += 1;
            return;
        };
        if stalled {
            // the promise is the stall tolerance, not the tolerance: counted apart
            self.stalled += 1;
            self.stalled_from_answer = self.stalled_from_answer.max(answer);
            return;
        }
        self.frames += 1;
        self.from_rest = self.from_rest.max(rest);
        self.from_answer = self.from_answer.max(answer);
        if answer > 1.0 {
            self.over += 1;
        } else if rest > 1.0 {
            self.elsewhere += 1;
        }
    }

    fn note(&self, label: &str, mode: HeadPoseMode, rig: &Rig) -> String {
        let s = rig.session.summary();
        format!(
            "\n{label}, {mode:?}: the session's measured rate {:.3} (plain map {:.3}, slow region {} vertices). Against a 1e-9 solve, every {}th converged frame ({} frames; {} whose 1e-9 solve did not settle in 1000 solves are left out): largest distance from the fixed point the answer is near {:.2} tolerances, {} frames over one tolerance; from the cold start's fixed point {:.2} tolerances, {} frames within the tolerance of a different fixed point than the cold start's. Checked frames that settled as stalled: {}, at most {:.2} tolerances from the fixed point they are near (the stall tolerance is {:.0}).\n",
            s.contraction_rate,
            s.plain_contraction_rate,
            s.slow_region_vertices,
            self.every,
            self.frames,
            self.unsettled,
            self.from_answer,
            self.over,
            self.from_rest,
            self.elsewhere,
            self.stalled,
            self.stalled_from_answer,
            rig.session.options().stall_tolerance / rig.session.options().tolerance,
        )
    }
}

/// What an image track did over the clip.
struct TrackRun {
    stats: ClipStats,
    /// Per frame with landmarks: (frame, per-feature distance from
    /// MediaPipe, px).
    dist: Vec<(usize, Vec<f64>)>,
    /// Per feature: the longest run of frames it was not measured (shot).
    longest: [usize; 16],
    /// Per feature: its relative texture, and whether it is flat.
    texture: Vec<f64>,
    flat: Vec<bool>,
    /// Tracking time per frame (no solve), ms.
    track_ms: Vec<f64>,
}

fn decode(p: &Path) -> Result<GrayImage, String> {
    visage::track::decode(&std::fs::read(p).map_err(|e| e.to_string())?, 1 << 26)
        .map_err(|e| e.to_string())
}

/// An image-track case's row, and with head pose removed its drift note.
fn track_case(
    ict: &Ict,
    clip: &Clip,
    dense: bool,
    mode: HeadPoseMode,
    correction: Option<&CorrectionParams>,
) -> Result<(String, String), String> {
    // the track's points: the 16 features, or every MediaPipe landmark
    // (their reference positions are the reference frame's landmarks)
    let ids = point_ids(dense);
    let reference_px: Vec<Option<Vec<f64>>> = ids
        .iter()
        .map(|&i| Some(vec![clip.reference[i][0], clip.reference[i][1]]))
        .collect();
    let rig = megamind_rig(
        ict,
        "features",
        clip.attachments(dense),
        reference_px,
        dense,
        mode,
        DeformOptions::default(),
    )?;
    let run = run_track(&rig, clip, dense, correction)?;
    let label = format!(
        "{}, image track ({})",
        if dense {
            "478 landmarks (errors of the 16 features)"
        } else {
            "16 features"
        },
        super::correction_name(correction)
    );
    let row = run.stats.row(&label, mode);
    let note = if mode == HeadPoseMode::Remove {
        drift_note(clip, &label, run)
    } else {
        String::new()
    };
    Ok((row, note))
}

/// A detection track's row: every frame image through the face models and the pipeline, as the
/// service runs a `landmarks` track on a session without reference points.
fn detection_case(ict: &Ict, clip: &Clip, dense: bool) -> Result<String, String> {
    let rig = Rig::new(
        &ict.neutral,
        &HandleSpec {
            field: "features",
            attachments: clip.attachments(dense),
            reference: None,
            mouth_corners: if dense { [61, 291] } else { [12, 13] },
        },
        &Anchors::Auto,
        DeformOptions::default(),
        RigConfig::default(),
    )
    .map_err(|e| e.to_string())?;
    let map = if dense {
        visage::face::PointMap::mediapipe()
    } else {
        visage::face::PointMap::features()
    };
    let models = visage::face::FaceModels::load().map_err(|e| e.to_string())?;
    let mut track = visage::face::DetectionTrack::new(&map, visage::face::NeutralChoice::default());
    let mut stats = ClipStats::default();
    let mut faceless = 0;
    for p in &clip.images {
        let img = image::open(p).map_err(|e| e.to_string())?.to_rgb8();
        let t = std::time::Instant::now();
        let out = track
            .frame(&rig, &map, &models, &img)
            .map_err(|e| e.to_string())?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        match out.face {
            Some(_) => stats.add(&out.frame, ms),
            None => faceless += 1,
        }
    }
    let label = format!(
        "{}, detection track (frames without a face: {faceless})",
        if dense {
            "468 landmarks, 3D"
        } else {
            "16 features, 3D"
        }
    );
    Ok(stats.row(&label, HeadPoseMode::Remove))
}

/// Runs the clip's frames through a track of `rig` from the reference frame.
fn run_track(
    rig: &Rig,
    clip: &Clip,
    dense: bool,
    correction: Option<&CorrectionParams>,
) -> Result<TrackRun, String> {
    // where each of the 16 features is among the track's points
    let at: Vec<usize> = if dense {
        MEDIAPIPE_FEATURES.to_vec()
    } else {
        (0..16).collect()
    };
    let tracker = Tracker::default();
    let pyr = std::sync::Arc::new(tracker.pyramid(decode(&clip.images[clip.first])?));
    let mut track = visage::track::ImageTrack::start(rig, pyr).map_err(|e| e.to_string())?;
    let texture: Vec<f64> = at
        .iter()
        .map(|&k| track.texture[k].unwrap_or(0.0))
        .collect();
    let flat = texture
        .iter()
        .map(|&t| correction.is_some_and(|c| t < c.min_texture))
        .collect();
    let mut run = TrackRun {
        stats: ClipStats::default(),
        dist: Vec::new(),
        longest: [0; 16],
        texture,
        flat,
        track_ms: Vec::new(),
    };
    let mut runs = [0usize; 16];
    for (n, path) in clip.images.iter().enumerate().skip(clip.first + 1) {
        let img = decode(path)?;
        let t = Instant::now();
        let Ok(out) = track.advance(rig, &tracker, correction, img, "frame") else {
            continue;
        };
        run.track_ms.push(ms(t) - out.frame.stats.solve_ms);
        if n < clip.shot_end {
            // a track follows one shot: the mesh is judged there
            run.stats.add(&out, ms(t));
            for k in 0..16 {
                runs[k] = if track.status[at[k]].measured() {
                    0
                } else {
                    runs[k] + 1
                };
                run.longest[k] = run.longest[k].max(runs[k]);
            }
        }
        if let Some(lm) = &clip.lms[n] {
            let d: Vec<f64> = MEDIAPIPE_FEATURES
                .iter()
                .zip(&at)
                .map(|(&i, &k)| {
                    let p = track.points[k];
                    ((lm[i][0] - p[0]).powi(2) + (lm[i][1] - p[1]).powi(2)).sqrt()
                })
                .collect();
            if std::env::var("VISAGE_BENCH_DEBUG").is_ok() && correction.is_some() {
                let m = track.status.iter().filter(|s| s.measured()).count();
                let c = track
                    .status
                    .iter()
                    .filter(|s| **s == visage::track::TrackStatus::Corrected)
                    .count();
                eprintln!(
                    "frame {n}: {:.1} px, {m} measured, {c} corrected",
                    d.iter().sum::<f64>() / 16.0
                );
            }
            run.dist.push((n, d));
        }
    }
    Ok(run)
}

/// The per-point drift note of a track: distance from MediaPipe over frames
/// 1–10, the shot and the clip, and the longest unmeasured runs.
fn drift_note(clip: &Clip, label: &str, mut run: TrackRun) -> String {
    let (first, shot_end) = (clip.first, clip.shot_end);
    // which frames: 0 = frames 1–10, 1 = the reference's shot, 2 = the clip
    let mean = |k: Option<usize>, span: u8| {
        let v: Vec<f64> = run
            .dist
            .iter()
            .filter(|(n, _)| match span {
                0 => *n <= first + 10,
                1 => *n < shot_end,
                _ => true,
            })
            .flat_map(|(_, d)| match k {
                Some(k) => vec![d[k]],
                None => d.clone(),
            })
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let mut note = String::new();
    let _ = write!(
        note,
        "\n\nImage track vs MediaPipe, {label}: mean distance, px, over frames {}–{}, over the reference's shot (frames {}–{}, up to the first scene cut) and over the whole clip (three more shots, two of another character); the shot's ratio to frames 1–10 (1.0 = no drift); longest run of frames a point was not measured within the shot (a point whose reference window is flat, relative texture under the setting's minimum, is predicted in every frame by design: \"flat\"; the all row counts the others); track ms median (no solve) {:.2}\n\n| point | texture | frames 1–10 | shot | ratio | clip | longest unmeasured run in shot |\n|---|---:|---:|---:|---:|---:|---:|\n| all | | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
        first + 1,
        first + 10,
        first + 1,
        shot_end - 1,
        percentile(&mut run.track_ms, 0.5),
        mean(None, 0),
        mean(None, 1),
        mean(None, 1) / mean(None, 0).max(1e-9),
        mean(None, 2),
        (0..16)
            .filter(|&k| !run.flat[k])
            .map(|k| run.longest[k])
            .max()
            .unwrap_or(0)
    );
    for (k, name) in visage::samples::FEATURE_NAMES.iter().enumerate() {
        let _ = write!(
            note,
            "\n| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
            run.texture[k],
            mean(Some(k), 0),
            mean(Some(k), 1),
            mean(Some(k), 1) / mean(Some(k), 0).max(1e-9),
            mean(Some(k), 2),
            if run.flat[k] {
                "flat".to_string()
            } else {
                run.longest[k].to_string()
            }
        );
    }
    note
}

/// A rig on the ICT face for the Megamind clip: `dense` is the MediaPipe
/// scheme (mouth corners are landmarks 61 and 291), else the 16 features.
pub(super) fn megamind_rig(
    ict: &Ict,
    field: &'static str,
    attachments: Vec<Option<Attachment>>,
    reference: Vec<Option<Vec<f64>>>,
    dense: bool,
    mode: visage::engine::pipeline::HeadPoseMode,
    options: DeformOptions,
) -> Result<Rig, String> {
    let mouth = if dense { [61, 291] } else { [12, 13] };
    let config = RigConfig {
        head_pose: mode,
        ..Default::default()
    };
    ict_rig_with(ict, field, attachments, reference, mouth, options, config)
}

/// A client's rig on the ICT face (auto anchors) for these points, their
/// neutral reference and mouth corners, with these options and settings.
pub(super) fn ict_rig_with(
    ict: &Ict,
    field: &'static str,
    attachments: Vec<Option<Attachment>>,
    reference: Vec<Option<Vec<f64>>>,
    mouth_corners: [usize; 2],
    options: DeformOptions,
    config: RigConfig,
) -> Result<Rig, String> {
    Rig::new(
        &ict.neutral,
        &HandleSpec {
            field,
            attachments,
            reference: Some(reference),
            mouth_corners,
        },
        &Anchors::Auto,
        options,
        config,
    )
    .map_err(|e| e.to_string())
}

/// Per-frame figures of a clip run, and their table row.
#[derive(Default)]
pub(super) struct ClipStats {
    pub(super) yaw: Vec<f64>,
    pub(super) pitch: Vec<f64>,
    pub(super) roll: Vec<f64>,
    pub(super) largest: Vec<f64>,
    pub(super) times: Vec<f64>,
    pub(super) solves: Vec<f64>,
    pub(super) jitter: Vec<f64>,
    pub(super) unconverged: usize,
    pub(super) stalled: usize,
    pub(super) implausible: usize,
    pub(super) held: usize,
    pub(super) prev: Option<Vec<[f64; 3]>>,
}

impl ClipStats {
    pub(super) fn add(&mut self, out: &visage::engine::pipeline::RigFrame, ms: f64) {
        self.times.push(ms);
        self.solves.push(out.frame.stats.iterations as f64);
        self.unconverged += usize::from(!out.frame.stats.converged);
        self.stalled += usize::from(out.frame.stats.settled == Settled::Stalled);
        if let Some(hp) = out.head_pose {
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                hp.rotation[3],
                hp.rotation[0],
                hp.rotation[1],
                hp.rotation[2],
            ));
            let (r, p, y) = q.euler_angles();
            self.pitch.push(r.to_degrees());
            self.yaw.push(p.to_degrees());
            self.roll.push(y.to_degrees());
        }
        self.largest.push(out.quality.max_displacement);
        self.implausible += usize::from(out.quality.implausible);
        self.held += usize::from(out.quality.pose_held);
        if let Some(p) = &self.prev {
            let n = out.displacements.len().max(1) as f64;
            self.jitter.push(
                out.displacements
                    .iter()
                    .zip(p)
                    .map(|(a, b)| norm(sub(*a, *b)))
                    .sum::<f64>()
                    / n,
            );
        }
        self.prev = Some(out.displacements.clone());
    }

    pub(super) fn row(&self, label: &str, mode: visage::engine::pipeline::HeadPoseMode) -> String {
        let range = |v: &[f64]| {
            if v.is_empty() {
                "–".to_string()
            } else {
                format!(
                    "{:.0} … {:.0}",
                    v.iter().copied().fold(f64::INFINITY, f64::min),
                    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                )
            }
        };
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        format!(
            "| {label} | {mode:?} | {} | {} | {} | {:.2} / {:.2} / {:.2} | {:.4} | {} / {} | {:.2} | {:.2} ({}; {} stalled) |\n",
            range(&self.yaw),
            range(&self.pitch),
            range(&self.roll),
            percentile(&mut self.largest.clone(), 0.5),
            percentile(&mut self.largest.clone(), 0.95),
            self.largest.iter().copied().fold(0.0, f64::max),
            mean(&self.jitter),
            self.implausible,
            self.held,
            percentile(&mut self.times.clone(), 0.5),
            mean(&self.solves),
            self.unconverged,
            self.stalled
        )
    }
}

/// Parses the Megamind clip's landmarks: per frame, 478 points or `None`.
pub(super) fn megamind_landmarks(dir: &Path) -> Result<Vec<Option<Vec<[f64; 3]>>>, String> {
    let text = std::fs::read_to_string(dir.join("mediapipe_landmarks.jsonl"))
        .map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
        out.push(v["landmarks"].as_array().map(|a| {
            a.iter()
                .map(|p| {
                    let q: Vec<f64> = p
                        .as_array()
                        .map(|x| x.iter().filter_map(|y| y.as_f64()).collect())
                        .unwrap_or_default();
                    [
                        q.first().copied().unwrap_or(0.0),
                        q.get(1).copied().unwrap_or(0.0),
                        q.get(2).copied().unwrap_or(0.0),
                    ]
                })
                .collect()
        }));
    }
    Ok(out)
}
