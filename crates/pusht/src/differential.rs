//! Differential testing against gym-pusht: replay episodes recorded in the reference environment
//! (`python/pusht_diff_record.py`: pymunk's state after every 100 Hz substep, and its contacts)
//! through [`PushTEnv`] from the same reset seed, and find where and how the two part.
//!
//! The deviation at a substep is the largest of |Δ agent position|∞, |Δ block origin|∞ and
//! R·|Δ angle| with R = 120 px (the distance from the block's origin to its farthest point, so
//! an angle error is counted as the displacement it causes there), in pixels.
//!
//! For each episode the report gives the first substep whose deviation exceeds the tolerance,
//! the jump there (the deviation minus the previous substep's), and both simulators' contacts at
//! that substep: which shapes, how many points, the normal and the signed distances.
use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors};
use serde::Serialize;

use crate::env::{EnvConfig, PushTEnv, SUBSTEPS};
use crate::error::PushTError;

/// The block's farthest point from its origin, px (the stem's end corners: √(15² + 120²) ≈ 121).
pub const ANGLE_RADIUS_PX: f64 = 120.0;

/// One recorded reference episode.
#[derive(Clone, Debug)]
pub struct Recorded {
    pub seed: u64,
    pub actions: Vec<[f64; 2]>,
    /// After the reset and after every substep: agent x, y, vx, vy, block x, y, angle, vx, vy, w.
    pub substeps: Vec<[f64; 10]>,
    /// Rows of [substep, shape a, shape b, count, nx, ny, (ax, ay, bx, by, distance) × 2].
    pub contacts: Vec<[f64; 16]>,
}

/// One contact pair, normalised so that shape `a` is the agent (4) or a wall (0–3) and `b` a
/// box of the block (5 bar, 6 stem), the normal pointing from `a` to `b`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ContactPair {
    pub a: u8,
    pub b: u8,
    pub count: usize,
    pub normal: [f64; 2],
    /// Points on shape `a`.
    pub points: Vec<[f64; 2]>,
    /// Signed distances (negative: penetration).
    pub depth: Vec<f64>,
}

/// Shape names for the report.
pub fn shape_name(id: u8) -> &'static str {
    match id {
        0 => "wall-left",
        1 => "wall-top",
        2 => "wall-right",
        3 => "wall-bottom",
        4 => "agent",
        5 => "bar",
        6 => "stem",
        _ => "?",
    }
}

/// How one episode compared.
#[derive(Clone, Debug, Default, Serialize)]
pub struct EpisodeDiff {
    pub seed: u64,
    pub steps: usize,
    /// Physics substeps, those after which the reference solver kept a contact pair, and those
    /// with two or more pairs (a block pushed against a wall, or by two faces): how hard the
    /// episode tests the solver.
    pub substeps: usize,
    pub contact_substeps: usize,
    pub multi_contact_substeps: usize,
    /// The first substep (0 = right after the reset) beyond the tolerance, and its env step (1-based).
    pub first_substep: Option<usize>,
    pub first_step: Option<usize>,
    /// The deviation there and its increase over the previous substep, px.
    pub deviation_at_first: f64,
    pub jump_px: f64,
    /// The largest deviation over the episode, and at its end, px.
    pub max_deviation: f64,
    pub final_deviation: f64,
    /// Reference and our contacts at the first deviating substep (and the one before it), in the
    /// solver's order.
    pub reference_contacts: Vec<ContactPair>,
    pub our_contacts: Vec<ContactPair>,
    pub reference_contacts_before: Vec<ContactPair>,
    pub our_contacts_before: Vec<ContactPair>,
}

/// An (N, `cols`) F64 tensor: recordings are float64 throughout, so F32 is refused.
fn f64s(st: &SafeTensors, path: &Path, key: &str, cols: usize) -> Result<Vec<f64>, PushTError> {
    let view = st.tensor(key).map_err(|_| PushTError::MissingKey { path: path.into(), key: key.into() })?;
    if view.dtype() != Dtype::F64 {
        return Err(PushTError::BadDtype { path: path.into(), key: key.into(), found: format!("{:?}", view.dtype()), expected: "F64".into() });
    }
    crate::replay::read_f64_matrix(path, &view, key, cols)
}

fn rows<const N: usize>(flat: &[f64]) -> Vec<[f64; N]> {
    flat.chunks_exact(N).map(|c| std::array::from_fn(|k| c[k])).collect()
}

/// Reads every episode of a recording (keys `NNNNN.actions`, `.substeps`, `.contacts`).
pub fn read_recording(path: &Path) -> Result<Vec<Recorded>, PushTError> {
    let bytes = std::fs::read(path).map_err(|source| PushTError::Io { path: path.into(), source })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| PushTError::Safetensors { path: path.into(), message: e.to_string() })?;
    let mut seeds: Vec<String> = st.names().iter().filter_map(|n| n.strip_suffix(".actions").map(str::to_string)).collect();
    seeds.sort();
    let mut out = Vec::with_capacity(seeds.len());
    for key in seeds {
        let seed: u64 = key.parse().map_err(|_| PushTError::MissingKey { path: path.into(), key: format!("{key}.actions (the prefix must be the reset seed)") })?;
        let actions = rows::<2>(&f64s(&st, path, &format!("{key}.actions"), 2)?);
        let substeps = rows::<10>(&f64s(&st, path, &format!("{key}.substeps"), 10)?);
        let contacts = rows::<16>(&f64s(&st, path, &format!("{key}.contacts"), 16)?);
        if substeps.len() != actions.len() * SUBSTEPS + 1 {
            return Err(PushTError::BadShape {
                path: path.into(),
                key: format!("{key}.substeps"),
                found: vec![substeps.len(), 10],
                expected: format!("({} = 10 × {} actions + 1, 10)", actions.len() * SUBSTEPS + 1, actions.len()),
            });
        }
        out.push(Recorded { seed, actions, substeps, contacts });
    }
    Ok(out)
}

/// The deviation between our state and a recorded substep, px (see the module doc).
pub fn deviation(env: &PushTEnv, reference: &[f64; 10]) -> f64 {
    let s = env.raw_state();
    let d = [(s[0] - reference[0]).abs(), (s[1] - reference[1]).abs(), (s[2] - reference[4]).abs(), (s[3] - reference[5]).abs(), ANGLE_RADIUS_PX * (s[4] - reference[6]).abs()];
    d.into_iter().fold(0.0, f64::max)
}

fn reference_pairs(rec: &Recorded, substep: usize) -> Vec<ContactPair> {
    let mut out: Vec<ContactPair> = rec
        .contacts
        .iter()
        .filter(|r| r[0] as usize == substep)
        .map(|r| {
            let (a, b, count) = (r[1] as u8, r[2] as u8, (r[3] as usize).min(2));
            // pymunk's order can put the box first; then the points on "a" are the row's b points.
            let swap = a > b;
            let sign = if swap { -1.0 } else { 1.0 };
            let point = |k: usize| if swap { [r[8 + 5 * k], r[9 + 5 * k]] } else { [r[6 + 5 * k], r[7 + 5 * k]] };
            ContactPair {
                a: a.min(b),
                b: a.max(b),
                count,
                normal: [sign * r[4], sign * r[5]],
                points: (0..count).map(point).collect(),
                depth: (0..count).map(|k| r[10 + 5 * k]).collect(),
            }
        })
        .collect();
    // pymunk lists a body's arbiters newest first (cpBodyPushArbiter), the reverse of the
    // solver's order: reversed, both lists are in the order the impulses are applied.
    out.reverse();
    out
}

fn our_pairs(env: &PushTEnv) -> Vec<ContactPair> {
    let out: Vec<ContactPair> = env
        .space()
        .arbiters()
        .into_iter()
        .map(|r| {
            let (a, b) = if r.pair < 2 { (4, 5 + r.pair as u8) } else { (((r.pair - 2) / 2) as u8, 5 + ((r.pair - 2) % 2) as u8) };
            ContactPair { a, b, count: r.count, normal: r.n, points: r.points[..r.count].to_vec(), depth: r.depth[..r.count].to_vec() }
        })
        .collect();
    out
}

/// Replays `rec` from `reset(seed)` substep by substep and compares every substep.
pub fn compare(rec: &Recorded, tolerance: f64) -> EpisodeDiff {
    let mut env = PushTEnv::new(EnvConfig { max_episode_steps: usize::MAX, ..Default::default() });
    env.reset(rec.seed);
    let mut prev_dev = 0.0;
    // One contact row per pair and substep.
    let mut pairs_per_substep = BTreeMap::<u64, usize>::new();
    for r in &rec.contacts {
        *pairs_per_substep.entry(r[0] as u64).or_default() += 1;
    }
    let mut diff = EpisodeDiff {
        seed: rec.seed,
        steps: rec.actions.len(),
        substeps: rec.substeps.len() - 1,
        contact_substeps: pairs_per_substep.len(),
        multi_contact_substeps: pairs_per_substep.values().filter(|&&n| n >= 2).count(),
        ..Default::default()
    };
    let mut ours_before = our_pairs(&env);
    let mut check = |env: &PushTEnv, k: usize, diff: &mut EpisodeDiff, ours_before: &mut Vec<ContactPair>| {
        let dev = deviation(env, &rec.substeps[k]);
        diff.max_deviation = diff.max_deviation.max(dev);
        diff.final_deviation = dev;
        let ours = our_pairs(env);
        if diff.first_substep.is_none() && dev > tolerance {
            diff.first_substep = Some(k);
            diff.first_step = Some(k.div_ceil(SUBSTEPS));
            diff.deviation_at_first = dev;
            diff.jump_px = dev - prev_dev;
            diff.reference_contacts = reference_pairs(rec, k);
            diff.our_contacts = ours.clone();
            if k > 0 {
                diff.reference_contacts_before = reference_pairs(rec, k - 1);
                diff.our_contacts_before = std::mem::take(ours_before);
            }
        }
        *ours_before = ours;
        prev_dev = dev;
    };
    check(&env, 0, &mut diff, &mut ours_before);
    for (i, a) in rec.actions.iter().enumerate() {
        for j in 0..SUBSTEPS {
            env.substep(*a);
            check(&env, i * SUBSTEPS + j + 1, &mut diff, &mut ours_before);
        }
        env.finish_step(0);
    }
    diff
}

/// A whole comparison: every episode of every recording.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    pub tolerance_px: f64,
    pub episodes: usize,
    pub steps: usize,
    /// Substeps compared, and those with one or more / two or more reference contact pairs.
    pub substeps: usize,
    pub contact_substeps: usize,
    pub multi_contact_substeps: usize,
    /// Episodes whose every substep is within the tolerance.
    pub exact_episodes: usize,
    pub worst_deviation_px: f64,
    pub worst_final_deviation_px: f64,
    /// Divergent episodes by class ([`classify`]).
    pub classes: BTreeMap<String, usize>,
    pub diverging: Vec<(String, EpisodeDiff)>,
}

/// A name for the contact situation where an episode first deviates: the reset (substep 0–1),
/// or the pairs of both simulators at that substep, in solver order, and whether they agree.
pub fn classify(d: &EpisodeDiff) -> String {
    let names = |v: &[ContactPair]| {
        let s: Vec<String> = v.iter().map(|p| format!("{}-{}×{}", shape_name(p.a), shape_name(p.b), p.count)).collect();
        if s.is_empty() { "none".to_string() } else { s.join(" → ") }
    };
    match d.first_substep {
        None => "exact".into(),
        Some(k) if k <= 1 => format!("reset: {}", names(&d.reference_contacts)),
        Some(_) => {
            let (r, o) = (names(&d.reference_contacts), names(&d.our_contacts));
            if r == o { format!("same pairs: {r}") } else { format!("pairs differ: ref {r} / ours {o}") }
        }
    }
}

/// Compares every episode of the recordings in `files`.
pub fn compare_files(files: &[std::path::PathBuf], tolerance: f64, mut progress: impl FnMut(usize)) -> Result<Report, PushTError> {
    let mut report = Report { tolerance_px: tolerance, ..Default::default() };
    for f in files {
        for rec in read_recording(f)? {
            let d = compare(&rec, tolerance);
            report.episodes += 1;
            report.steps += d.steps;
            report.substeps += d.substeps;
            report.contact_substeps += d.contact_substeps;
            report.multi_contact_substeps += d.multi_contact_substeps;
            report.worst_deviation_px = report.worst_deviation_px.max(d.max_deviation);
            report.worst_final_deviation_px = report.worst_final_deviation_px.max(d.final_deviation);
            let class = classify(&d);
            if d.first_substep.is_none() {
                report.exact_episodes += 1;
            } else {
                *report.classes.entry(class.clone()).or_default() += 1;
                report.diverging.push((format!("{}", f.display()), d));
            }
            progress(report.episodes);
        }
    }
    Ok(report)
}
