//! The synthetic AudioMaze-like demo recording, with its ground truth.
//!
//! A person walks a maze path through a 6 x 6.5 m room (5 x 5 cells), turns, stops, and
//! now and then reaches out with the right hand. 32 LEDs sit on a plausible body as in the
//! `audiomaze32` model: rigid clusters are rigid up to about 1 mm of soft-tissue jitter, the
//! arm and knee markers move with their joints. The observation adds what PhaseSpace data
//! suffers from: occlusions of every length from 2 frames to several seconds (more at the
//! hand and the feet, some taking a whole body at once), a few gross LED jumps, and a right
//! knee that is dead for the whole recording. The truth (every marker, every frame) is kept
//! so that accuracy can be measured.
//!
//! Kinematics are a simple sagittal-plane gait model, not a physics simulation: leg angles
//! follow the gait phase, the pelvis height keeps the stance foot on the floor, and the hip
//! swing amplitude is matched to the walking speed so the stance foot barely slides.

use crate::io::eeglab::{self, SetLayout};
use crate::io::mat::Array;
use crate::io::{self, IoError, SaveOptions};
use crate::model::{
    LengthUnit, MarkerIndex, Provenance, Recording, SignedAxis, SourceInfo, axes::Axis,
};
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, LogNormal, Normal};
use serde::Serialize;
use std::f64::consts::{PI, TAU};
use std::path::{Path, PathBuf};

/// The ground truth of the default demo of `seconds` from `seed`: the tests' recording.
#[cfg(test)]
pub(crate) fn truth(seconds: f64, seed: u64) -> Recording {
    generate(&DemoConfig {
        seconds,
        seed,
        ..Default::default()
    })
    .truth
}

/// What to synthesise.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    pub seconds: f64,
    pub seed: u64,
    pub rate_hz: f64,
    /// The up axis of the written coordinates (PhaseSpace setups differ; +Y by default).
    pub up: SignedAxis,
    /// Markers without a single valid sample (the right knee, marker 22, by default).
    pub dead_markers: Vec<MarkerIndex>,
    /// Multiplies every occlusion rate (0 gives a complete recording apart from dead markers).
    pub occlusion_scale: f64,
    /// Gross LED jumps per minute over all markers.
    pub jumps_per_minute: f64,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            seconds: 60.0,
            seed: 1,
            rate_hz: 480.0,
            up: SignedAxis::PLUS_Y,
            dead_markers: vec![MarkerIndex(21)],
            occlusion_scale: 1.0,
            jumps_per_minute: 3.0,
        }
    }
}

/// A hidden stretch of one marker.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct GapEvent {
    /// 1-based marker number.
    pub marker: usize,
    /// 0-based first frame.
    pub start_frame: usize,
    pub frames: usize,
}

/// A stretch where a marker reports a wrong position (a reflection or LED mix-up).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct JumpEvent {
    pub marker: usize,
    pub start_frame: usize,
    pub frames: usize,
    pub offset_mm: [f64; 3],
}

/// What the observation hides and corrupts, in the order it was generated.
#[derive(Clone, Debug, Serialize, Default)]
pub struct DemoEvents {
    pub seed: u64,
    pub seconds: f64,
    pub rate_hz: f64,
    pub up: String,
    pub dead_markers: Vec<usize>,
    pub gaps: Vec<GapEvent>,
    pub jumps: Vec<JumpEvent>,
    /// What the person did: `("stop" | "reach", 0-based frame)`.
    pub behaviour: Vec<(String, usize)>,
    /// Share of the frames with the right arm more than half out.
    pub reach_fraction: f64,
}

pub struct Demo {
    /// What the suit reports: gaps, jumps, measurement noise.
    pub recording: Recording,
    /// Where the markers were: every marker, every frame.
    pub truth: Recording,
    pub events: DemoEvents,
}

/// The audiomaze32 labels, in marker order.
pub fn labels() -> Vec<String> {
    crate::model::MarkerModel::audiomaze32()
        .labels
        .unwrap_or_else(|| (1..=32).map(|i| i.to_string()).collect())
}

// ---------------------------------------------------------------------------------------------
// Walking through the maze

const ROOM_X_MM: f64 = 6000.0;
const ROOM_Y_MM: f64 = 6500.0;
const CELLS: i32 = 5;
const WALK_SPEED_MM_S: f64 = 1100.0;
const STRIDE_MM: f64 = 1300.0;
const THIGH_MM: f64 = 450.0;
const SHANK_MM: f64 = 430.0;
const ANKLE_HEIGHT_MM: f64 = 80.0;

fn cell_centre(c: (i32, i32)) -> (f64, f64) {
    let w = ROOM_X_MM / CELLS as f64;
    let h = ROOM_Y_MM / CELLS as f64;
    (
        -ROOM_X_MM / 2.0 + (c.0 as f64 + 0.5) * w,
        -ROOM_Y_MM / 2.0 + (c.1 as f64 + 0.5) * h,
    )
}

/// A slowly wandering value, for head turns and soft tissue: an Ornstein-Uhlenbeck process
/// smoothed by two first-order low-passes (time constant `SMOOTH_S`), so that it has no
/// frame-to-frame jitter (a bare OU process is rough at every scale: a head turned by one
/// jumped about a millimetre from frame to frame, which no real body does and which hid
/// LED jumps among the truth's own steps).
struct Wander {
    raw: f64,
    smooth: [f64; 2],
    decay: f64,
    noise: f64,
    alpha: f64,
}

/// Time constant of the wander's smoothing, s.
const SMOOTH_S: f64 = 0.08;

impl Wander {
    fn new(sd: f64, tau_s: f64, dt: f64) -> Self {
        let decay = (-dt / tau_s).exp();
        Wander {
            raw: 0.0,
            smooth: [0.0; 2],
            decay,
            noise: sd * (1.0 - decay * decay).sqrt(),
            alpha: 1.0 - (-dt / SMOOTH_S).exp(),
        }
    }

    fn step(&mut self, rng: &mut impl Rng) -> f64 {
        let n: f64 = rng.sample(rand_distr::StandardNormal);
        self.raw = self.raw * self.decay + self.noise * n;
        self.smooth[0] += self.alpha * (self.raw - self.smooth[0]);
        self.smooth[1] += self.alpha * (self.smooth[0] - self.smooth[1]);
        self.smooth[1]
    }
}

/// Person state: the navigation controller and behaviour.
struct Walker {
    pos: (f64, f64),
    heading: f64,
    speed: f64,
    phase: f64,
    cell: (i32, i32),
    visited: Vec<(i32, i32)>,
    target: (i32, i32),
    stop_left_s: f64,
    reach_at_s: Option<(f64, f64)>,
    /// How far the arm is out (0..1), smoothed; `reach_lag` is the first smoothing stage.
    reach: f64,
    reach_lag: f64,
    reach_dir: f64,
    reach_elapsed_s: f64,
}

impl Walker {
    fn new(rng: &mut impl Rng) -> Self {
        let cell = (rng.random_range(0..CELLS), rng.random_range(0..CELLS));
        let mut w = Walker {
            pos: cell_centre(cell),
            heading: rng.random_range(0.0..TAU),
            speed: 0.0,
            phase: 0.0,
            cell,
            visited: vec![cell],
            target: cell,
            stop_left_s: 1.0,
            reach_at_s: None,
            reach: 0.0,
            reach_lag: 0.0,
            reach_dir: 0.0,
            reach_elapsed_s: 0.0,
        };
        w.target = w.next_cell(rng);
        w
    }

    /// The next cell of a maze path: an unvisited neighbour if any (a self-avoiding walk),
    /// otherwise any neighbour (backtracking out of a dead end).
    fn next_cell(&mut self, rng: &mut impl Rng) -> (i32, i32) {
        let (x, y) = self.cell;
        let all: Vec<(i32, i32)> = [(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)]
            .into_iter()
            .filter(|c| (0..CELLS).contains(&c.0) && (0..CELLS).contains(&c.1))
            .collect();
        let fresh: Vec<_> = all
            .iter()
            .copied()
            .filter(|c| !self.visited.contains(c))
            .collect();
        let pick = if fresh.is_empty() { &all } else { &fresh };
        if fresh.is_empty() && self.visited.len() > 12 {
            self.visited.clear();
        }
        pick[rng.random_range(0..pick.len())]
    }

    fn step(&mut self, dt: f64, rng: &mut impl Rng) {
        // Reaching: the arm goes out and comes back smoothly (two low-passes of a 0/1 goal),
        // while stopped (a short reach) or while walking slowly (feeling the way, seconds).
        if let Some((delay, hold)) = self.reach_at_s {
            self.reach_elapsed_s += dt;
            if self.reach_elapsed_s > delay + hold {
                self.reach_at_s = None;
            }
        }
        let goal = match self.reach_at_s {
            Some((delay, _)) if self.reach_elapsed_s >= delay => 1.0,
            _ => 0.0,
        };
        let a = 1.0 - (-dt / REACH_SMOOTH_S).exp();
        self.reach_lag += a * (goal - self.reach_lag);
        self.reach += a * (self.reach_lag - self.reach);
        if self.stop_left_s > 0.0 {
            self.stop_left_s -= dt;
            self.speed = (self.speed - 1500.0 * dt).max(0.0);
        } else {
            let goal = cell_centre(self.target);
            let (dx, dy) = (goal.0 - self.pos.0, goal.1 - self.pos.1);
            let dist = dx.hypot(dy);
            if dist < 200.0 {
                self.cell = self.target;
                self.visited.push(self.cell);
                self.target = self.next_cell(rng);
                if rng.random_bool(0.3) {
                    self.stop_left_s = rng.random_range(1.5..4.0);
                    if self.reach_at_s.is_none() && rng.random_bool(0.6) {
                        let hold = rng.random_range(0.4..1.2);
                        self.reach_at_s = Some((rng.random_range(0.1..0.3), hold));
                        self.reach_elapsed_s = 0.0;
                        self.reach_dir = rng.random_range(-0.6..0.3);
                    }
                } else if self.reach_at_s.is_none() && rng.random_bool(0.1) {
                    // Feeling the way ahead while walking on, for seconds.
                    self.reach_at_s = Some((0.0, rng.random_range(2.0..7.0)));
                    self.reach_elapsed_s = 0.0;
                    self.reach_dir = rng.random_range(-0.4..0.2);
                }
            }
            let want = dy.atan2(dx);
            let err = wrap_angle(want - self.heading);
            let max_turn = 1.6 * dt;
            self.heading += err.clamp(-max_turn, max_turn);
            let desired = if err.abs() > 1.0 {
                0.25
            } else {
                1.0 - 0.5 * err.abs()
            } * WALK_SPEED_MM_S
                // Slower with the arm out.
                * (1.0 - 0.4 * self.reach);
            let accel = 900.0 * dt;
            self.speed += (desired - self.speed).clamp(-accel, accel);
        }
        self.pos.0 += self.speed * self.heading.cos() * dt;
        self.pos.1 += self.speed * self.heading.sin() * dt;
        // Stride shortens with speed; the phase advances by distance over stride.
        let s = (self.speed / WALK_SPEED_MM_S).clamp(0.0, 1.5);
        let stride = STRIDE_MM * s.sqrt().max(0.2);
        self.phase = (self.phase + self.speed * dt / stride).fract();
    }
}

/// Time constant of each of the reach's two smoothing stages, s.
const REACH_SMOOTH_S: f64 = 0.15;

fn wrap_angle(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

fn bump(p: f64, centre: f64, width: f64) -> f64 {
    // Periodic in p (gait phase in [0, 1)).
    let d = wrap_angle(TAU * (p - centre)) / TAU;
    (-0.5 * (d / width).powi(2)).exp()
}

/// Joint angles of one leg at gait phase `p` (0 = heel strike), scaled by `s` (0 standing).
fn leg_angles(p: f64, s: f64, amplitude: f64) -> (f64, f64, f64) {
    let hip = amplitude * (TAU * p).cos();
    let knee = (3.0 + s * (12.0 * bump(p, 0.15, 0.07) + 58.0 * bump(p, 0.72, 0.09))).to_radians();
    let foot_pitch = s * (18.0 * bump(p, 0.62, 0.05) - 8.0 * bump(p, 0.97, 0.04)).to_radians();
    (hip, knee, foot_pitch)
}

/// The true marker positions of one frame, Z-up, millimetres.
fn pose_markers(w: &Walker, wander: &[f64; 4], out: &mut [Vector3<f64>; 32]) {
    let s = (w.speed / WALK_SPEED_MM_S).clamp(0.0, 1.5);
    // The hip swing goes to zero with the speed, continuously (the stride's floor of 0.2 is
    // for the phase advance only: with it here the legs snapped by centimetres in one frame
    // whenever the walker started or stopped).
    let swing = if s >= 0.25 { s.sqrt() } else { 2.0 * s };
    let amplitude = STRIDE_MM * swing / ((THIGH_MM + SHANK_MM) * TAU);
    let rp = w.phase;
    let lp = (w.phase + 0.5).fract();
    let legs = [
        leg_angles(rp, s.min(1.0), amplitude),
        leg_angles(lp, s.min(1.0), amplitude),
    ];
    let vertical =
        |(hip, knee, _): (f64, f64, f64)| THIGH_MM * hip.cos() + SHANK_MM * (hip - knee).cos();
    let pelvis_z = vertical(legs[0]).max(vertical(legs[1])) + ANKLE_HEIGHT_MM;

    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), w.heading);
    let pelvis = Vector3::new(w.pos.0, w.pos.1, pelvis_z);
    let world = |local: Vector3<f64>| pelvis + yaw * local;

    // Torso: lean, sway and twist with the gait.
    let twist = 0.07 * s * (TAU * rp).sin();
    let sway = 0.03 * s * (TAU * rp).cos();
    let torso_rot = yaw * Rotation3::from_euler_angles(sway, 0.08 + 0.1 * w.reach, twist);
    let torso = |local: Vector3<f64>| pelvis + torso_rot * local;
    out[7] = torso(Vector3::new(110.0, 0.0, 420.0));
    out[8] = torso(Vector3::new(90.0, 110.0, 380.0));
    out[9] = torso(Vector3::new(-95.0, 0.0, 520.0));
    out[10] = torso(Vector3::new(90.0, -110.0, 380.0));
    out[20] = torso(Vector3::new(40.0, -150.0, 80.0));
    out[26] = torso(Vector3::new(40.0, 150.0, 80.0));

    // Head: looks around, and towards the hand while reaching.
    let head_rot = torso_rot
        * Rotation3::from_euler_angles(
            0.0,
            0.15 * wander[1] + 0.2 * w.reach,
            0.5 * wander[0] + w.reach * w.reach_dir,
        );
    let neck = torso(Vector3::new(0.0, 0.0, 560.0));
    let head = |local: Vector3<f64>| neck + head_rot * (Vector3::new(20.0, 0.0, 130.0) + local);
    out[0] = head(Vector3::new(40.0, 45.0, 95.0));
    out[1] = head(Vector3::new(40.0, -45.0, 95.0));
    out[2] = head(Vector3::new(-45.0, 45.0, 90.0));
    out[3] = head(Vector3::new(-45.0, -45.0, 90.0));
    out[4] = head(Vector3::new(0.0, 82.0, 25.0));
    out[5] = head(Vector3::new(102.0, 0.0, 0.0));
    out[6] = head(Vector3::new(0.0, -82.0, 25.0));

    // Right arm: swings against the right leg; reaching lifts it forward.
    let swing = -0.35 * s * (TAU * rp).cos();
    let flex = (1.0 - w.reach) * swing + w.reach * 1.35;
    let abduct = 0.08 + w.reach * (0.25 - w.reach_dir * 0.5);
    let elbow = (1.0 - w.reach) * (0.35 + 0.2 * s * (1.0 - (TAU * rp).cos())) + w.reach * 0.1;
    let arm_rot = torso_rot
        * Rotation3::from_axis_angle(&Vector3::x_axis(), -abduct)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), -flex);
    let shoulder = torso(Vector3::new(0.0, -190.0, 470.0));
    let upper = arm_rot * Vector3::new(0.0, 0.0, -300.0);
    let elbow_pos = shoulder + upper;
    let fore_rot = arm_rot * Rotation3::from_axis_angle(&Vector3::y_axis(), -elbow);
    let wrist_pos = elbow_pos + fore_rot * Vector3::new(0.0, 0.0, -270.0);
    let lateral = arm_rot * Vector3::new(0.0, -1.0, 0.0);
    out[11] = shoulder + torso_rot * Vector3::new(0.0, -15.0, 45.0) + 0.07 * upper;
    out[12] = elbow_pos + 35.0 * lateral;
    out[13] = elbow_pos - 35.0 * lateral;
    out[14] = wrist_pos + fore_rot * Vector3::new(-25.0, 0.0, 0.0);
    let hand = |local: Vector3<f64>| wrist_pos + fore_rot * local;
    out[15] = hand(Vector3::new(10.0, -35.0, -180.0));
    out[16] = hand(Vector3::new(15.0, -12.0, -195.0));
    out[17] = hand(Vector3::new(15.0, 12.0, -190.0));
    out[18] = hand(Vector3::new(10.0, 32.0, -170.0));
    out[19] = hand(Vector3::new(-28.0, 0.0, -80.0));

    // Legs, in the pelvis' yaw frame.
    for (side, &(hip, knee, foot_pitch)) in legs.iter().enumerate() {
        let y = if side == 0 { -90.0 } else { 90.0 };
        let out_dir = if side == 0 { -1.0 } else { 1.0 };
        let thigh = Vector3::new(hip.sin(), 0.0, -hip.cos());
        let shank = Vector3::new((hip - knee).sin(), 0.0, -(hip - knee).cos());
        let hip_pos = Vector3::new(0.0, y, 0.0);
        let knee_pos = hip_pos + THIGH_MM * thigh;
        let ankle = knee_pos + SHANK_MM * shank;
        let fwd = Vector3::new(foot_pitch.cos(), 0.0, -foot_pitch.sin());
        let up = Vector3::new(foot_pitch.sin(), 0.0, foot_pitch.cos());
        let lat = Vector3::new(0.0, out_dir, 0.0);
        let foot = |a: f64, l: f64, u: f64| world(ankle + a * fwd + l * lat + u * up);
        let (knee_i, foot_i) = if side == 0 { (21, 22) } else { (27, 28) };
        out[knee_i] = world(knee_pos + 50.0 * lat + Vector3::new(15.0, 0.0, 0.0));
        out[foot_i] = foot(-55.0, 0.0, -45.0);
        out[foot_i + 1] = foot(150.0, -10.0, -50.0);
        out[foot_i + 2] = foot(95.0, 45.0, -40.0);
        out[foot_i + 3] = foot(55.0, -5.0, 5.0);
    }
}

/// Rotation from the generator's Z-up frame to the requested up axis (right-handed).
fn to_output(up: SignedAxis, p: Vector3<f64>) -> [f64; 3] {
    let v = match up.axis {
        Axis::Z => p,
        Axis::Y => Vector3::new(p.x, p.z, -p.y),
        Axis::X => Vector3::new(p.z, p.x, p.y),
    };
    let v = if up.positive {
        v
    } else {
        // Half a turn about an axis perpendicular to up keeps the frame right-handed.
        let k = up.axis.index();
        let mut w = v;
        w[k] = -v[k];
        w[(k + 1) % 3] = -v[(k + 1) % 3];
        w
    };
    [v.x, v.y, v.z]
}

/// Synthesises the demo recording and its truth.
pub fn generate(cfg: &DemoConfig) -> Demo {
    let rate = cfg.rate_hz;
    let dt = 1.0 / rate;
    let frames = (cfg.seconds * rate).round().max(1.0) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut walker = Walker::new(&mut rng);
    let mut wander = [
        Wander::new(0.6, 2.5, dt),
        Wander::new(0.4, 1.5, dt),
        Wander::new(1.0, 1.0, dt),
        Wander::new(1.0, 1.0, dt),
    ];
    // Soft tissue: each marker drifts about 0.6 mm around its place (more for non-rigid ones).
    let model = crate::model::MarkerModel::audiomaze32();
    let mut tissue: Vec<[Wander; 3]> = (0..32)
        .map(|m| {
            let sd = if model.body_of(MarkerIndex(m)).is_some() {
                0.6
            } else {
                2.0
            };
            [
                Wander::new(sd, 0.4, dt),
                Wander::new(sd, 0.4, dt),
                Wander::new(sd, 0.4, dt),
            ]
        })
        .collect();
    let noise = Normal::new(0.0, 0.2).unwrap_or_else(|_| unreachable!());

    let mut truth_pos = Vec::with_capacity(frames * 32);
    let mut obs_pos = Vec::with_capacity(frames * 32);
    let mut markers = [Vector3::zeros(); 32];
    let mut behaviour = Vec::new();
    let mut reaching_frames = 0usize;
    for frame in 0..frames {
        let (was_stopped, was_reaching) = (walker.stop_left_s > 0.0, walker.reach > 0.5);
        walker.step(dt, &mut rng);
        if walker.stop_left_s > 0.0 && !was_stopped {
            behaviour.push(("stop".to_owned(), frame));
        }
        reaching_frames += (walker.reach > 0.5) as usize;
        if walker.reach > 0.5 && !was_reaching {
            behaviour.push(("reach".to_owned(), frame));
        }
        let wv = [
            wander[0].step(&mut rng),
            wander[1].step(&mut rng),
            wander[2].step(&mut rng),
            wander[3].step(&mut rng),
        ];
        pose_markers(&walker, &wv, &mut markers);
        for (m, p) in markers.iter().enumerate() {
            let t = &mut tissue[m];
            let soft = Vector3::new(
                t[0].step(&mut rng),
                t[1].step(&mut rng),
                t[2].step(&mut rng),
            );
            let truth = to_output(cfg.up, p + soft);
            truth_pos.push(truth.map(|v| v as f32));
            let n = [
                noise.sample(&mut rng),
                noise.sample(&mut rng),
                noise.sample(&mut rng),
            ];
            obs_pos.push([0, 1, 2].map(|k| (truth[k] + n[k]) as f32));
        }
    }

    // Occlusions: independent gaps per marker, plus whole-body dropouts.
    let mut events = DemoEvents {
        seed: cfg.seed,
        seconds: cfg.seconds,
        rate_hz: rate,
        up: cfg.up.to_string(),
        dead_markers: cfg.dead_markers.iter().map(|m| m.one_based()).collect(),
        behaviour,
        reach_fraction: reaching_frames as f64 / frames as f64,
        ..Default::default()
    };
    let gap_len = LogNormal::new((0.08 * rate).ln(), 1.3).unwrap_or_else(|_| unreachable!());
    let body_gap_len = LogNormal::new((0.3 * rate).ln(), 0.9).unwrap_or_else(|_| unreachable!());
    let max_gap = (6.0 * rate) as usize;
    let hide = |events: &mut DemoEvents, marker: usize, start: usize, len: usize| {
        let len = len.clamp(2, max_gap).min(frames.saturating_sub(start));
        if len > 0 {
            events.gaps.push(GapEvent {
                marker: MarkerIndex(marker).one_based(),
                start_frame: start,
                frames: len,
            });
        }
    };
    let rate_per_s = |m: usize| -> f64 {
        match model
            .body_of(MarkerIndex(m))
            .map(|b| model.rigid_bodies[b].name.as_str())
        {
            Some("Hand") => 0.5,
            Some("FootR") | Some("FootL") => 0.35,
            Some("Head") => 0.08,
            Some(_) => 0.12,
            None => 0.2,
        }
    };
    for m in 0..32 {
        let lambda = rate_per_s(m) * cfg.occlusion_scale / rate;
        if lambda <= 0.0 {
            continue;
        }
        let mut f = 0usize;
        loop {
            let u: f64 = rng.random_range(f64::EPSILON..1.0);
            f += (-u.ln() / lambda) as usize + 1;
            if f >= frames {
                break;
            }
            let len = gap_len.sample(&mut rng) as usize;
            hide(&mut events, m, f, len);
            f += len;
        }
    }
    for body in &model.rigid_bodies {
        let per_s = if body.name == "Hand" { 0.05 } else { 0.02 };
        let lambda = per_s * cfg.occlusion_scale / rate;
        if lambda <= 0.0 {
            continue;
        }
        let mut f = 0usize;
        loop {
            let u: f64 = rng.random_range(f64::EPSILON..1.0);
            f += (-u.ln() / lambda) as usize + 1;
            if f >= frames {
                break;
            }
            let len = (body_gap_len.sample(&mut rng) as usize).min((4.0 * rate) as usize);
            for &m in &body.markers {
                hide(&mut events, m.0, f, len);
            }
            f += len;
        }
        // Now and then a body is hidden for seconds (the person turned away, an arm over
        // the head): what the temporal bridges cannot span.
        let per_s = if body.name == "Hand" { 0.012 } else { 0.006 };
        let lambda = per_s * cfg.occlusion_scale / rate;
        let mut f = 0usize;
        while lambda > 0.0 && f < frames {
            let u: f64 = rng.random_range(f64::EPSILON..1.0);
            f += (-u.ln() / lambda) as usize + 1;
            if f >= frames {
                break;
            }
            let len = (rng.random_range(1.5..6.0) * rate) as usize;
            for &m in &body.markers {
                hide(&mut events, m.0, f, len);
            }
            f += len;
        }
    }
    // LED jumps: a marker reports a point 2-40 cm away (log-uniform) for a moment.
    let n_jumps = (cfg.jumps_per_minute * cfg.seconds / 60.0).round() as usize;
    for _ in 0..n_jumps {
        let m = loop {
            let m = rng.random_range(0..32);
            if !cfg.dead_markers.contains(&MarkerIndex(m)) {
                break m;
            }
        };
        let start = rng.random_range(0..frames);
        let len = rng.random_range(1..=30).min(frames - start);
        let dir = Vector3::new(
            rng.sample::<f64, _>(rand_distr::StandardNormal),
            rng.sample::<f64, _>(rand_distr::StandardNormal),
            rng.sample::<f64, _>(rand_distr::StandardNormal),
        )
        .normalize();
        let off = dir * 20.0 * 20.0f64.powf(rng.random::<f64>());
        events.jumps.push(JumpEvent {
            marker: MarkerIndex(m).one_based(),
            start_frame: start,
            frames: len,
            offset_mm: [off.x, off.y, off.z],
        });
    }

    let labels = labels();
    let mut source = SourceInfo::new("demo", LengthUnit::Metres);
    source.first_frame = 1;
    let truth = Recording::from_positions_mm(rate, labels.clone(), truth_pos, source.clone())
        .unwrap_or_else(|_| unreachable!("the demo builds whole frames"));
    for j in &events.jumps {
        let Some(m) = MarkerIndex::from_one_based(j.marker) else {
            continue;
        };
        for f in j.start_frame..j.start_frame + j.frames {
            let p = &mut obs_pos[f * 32 + m.0];
            for (v, o) in p.iter_mut().zip(j.offset_mm) {
                *v += o as f32;
            }
        }
    }
    let mut recording = Recording::from_positions_mm(rate, labels, obs_pos, source)
        .unwrap_or_else(|_| unreachable!("the demo builds whole frames"));
    for g in &events.gaps {
        let Some(m) = MarkerIndex::from_one_based(g.marker) else {
            continue;
        };
        for f in g.start_frame..g.start_frame + g.frames {
            recording.set_missing(f, m);
        }
    }
    for &m in &cfg.dead_markers {
        for f in 0..frames {
            recording.set_missing(f, m);
        }
    }
    debug_assert!(
        recording
            .provenance_all()
            .iter()
            .all(|p| *p == Provenance::MEASURED || *p == Provenance::MISSING)
    );
    Demo {
        recording,
        truth,
        events,
    }
}

/// The sidecar paths for a demo written to `path`: `NAME.truth.EXT` and `NAME.truth.json`.
pub fn truth_paths(path: &Path) -> (PathBuf, PathBuf) {
    let stem = path
        .file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    let ext = path
        .extension()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    (
        path.with_file_name(format!("{stem}.truth.{ext}")),
        path.with_file_name(format!("{stem}.truth.json")),
    )
}

/// Writes the demo (in metres, as PhaseSpace records) and its truth sidecars. A `.set` is a
/// whole EEGLAB dataset in the given layout, with the PhaseSpace stream at
/// `EEG.etc.audiomaze.phaseSpaceData`.
pub fn write(demo: &Demo, path: &Path, set_layout: SetLayout) -> Result<Vec<PathBuf>, IoError> {
    let opts = SaveOptions {
        units: LengthUnit::Metres,
        backup: true,
    };
    let (truth_data, truth_json) = truth_paths(path);
    if io::Format::from_path(path) == Some(io::Format::EeglabSet) {
        write_set(demo, &demo.recording, path, set_layout)?;
        write_set(demo, &demo.truth, &truth_data, set_layout)?;
    } else {
        io::save(&demo.recording, path, &opts)?;
        io::save(&demo.truth, &truth_data, &opts)?;
    }
    let json = serde_json::to_vec_pretty(&demo.events)
        .map_err(|e| IoError::format(&truth_json, e.to_string()))?;
    io::atomic::write_atomic(&truth_json, true, |w| w.write_all(&json))?;
    Ok(vec![path.to_owned(), truth_data, truth_json])
}

/// The PhaseSpace LSL stream's layout: float32 channels x time, per marker X, Y, Z in metres
/// and Conf (1 seen, -1 not seen), then a trigger channel. Like the real suit, samples that
/// were not seen still carry plausible coordinates (the true ones here); only Conf tells.
pub fn phasespace_stream(demo: &Demo, rec: &Recording) -> Array {
    let (t_n, m_n) = (rec.frames(), rec.markers());
    let channels = 4 * m_n + 1;
    let mut v = vec![0.0f32; channels * t_n];
    let dead: Vec<usize> = demo
        .events
        .dead_markers
        .iter()
        .filter_map(|&m| MarkerIndex::from_one_based(m).map(|m| m.0))
        .collect();
    let triggers: std::collections::HashSet<usize> =
        demo.events.behaviour.iter().map(|b| b.1).collect();
    for t in 0..t_n {
        let col = &mut v[t * channels..(t + 1) * channels];
        for m in 0..m_n {
            let seen = rec.position_mm(t, MarkerIndex(m));
            let xyz = match seen {
                Some(p) => p,
                None if dead.contains(&m) => [0.0; 3],
                None => demo
                    .truth
                    .position_mm(t, MarkerIndex(m))
                    .unwrap_or([0.0; 3]),
            };
            for k in 0..3 {
                col[4 * m + k] = xyz[k] / 1000.0;
            }
            col[4 * m + 3] = if seen.is_some() { 1.0 } else { -1.0 };
        }
        col[4 * m_n] = if triggers.contains(&t) { 1.0 } else { 0.0 };
    }
    Array::single("", vec![channels, t_n], &v)
}

/// Four EEG-like channels (10 Hz alpha and slower waves over noise, microvolts).
fn synthetic_eeg(frames: usize, rate_hz: f64, seed: u64) -> (Vec<f32>, Vec<String>) {
    let labels: Vec<String> = ["Fz", "Cz", "Pz", "Oz"].map(String::from).to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xEE6);
    let mut out = Vec::with_capacity(frames * labels.len());
    let mut drift = [0.0f64; 4];
    for t in 0..frames {
        let s = t as f64 / rate_hz;
        for (c, d) in drift.iter_mut().enumerate() {
            let n: f64 = rng.sample(rand_distr::StandardNormal);
            *d = 0.995 * *d + 0.5 * n;
            let alpha = (8.0 + 4.0 * c as f64) * (TAU * 10.0 * s + c as f64).sin();
            out.push((alpha + 6.0 * (TAU * 1.3 * s).sin() + *d + 2.0 * n) as f32);
        }
    }
    (out, labels)
}

fn write_set(demo: &Demo, rec: &Recording, path: &Path, layout: SetLayout) -> Result<(), IoError> {
    let (eeg, labels) = synthetic_eeg(rec.frames(), rec.rate_hz(), demo.events.seed);
    let events: Vec<(String, f64)> = demo
        .events
        .behaviour
        .iter()
        .map(|(k, f)| (k.clone(), (*f + 1) as f64))
        .collect();
    let name = path
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    let mat = eeglab::new_dataset(&eeglab::NewDataset {
        setname: "mocapfix demo",
        filename: &name,
        srate_hz: rec.rate_hz(),
        eeg_uv: &eeg,
        channel_labels: &labels,
        events: &events,
        mocap: phasespace_stream(demo, rec),
        layout,
    });
    io::atomic::write_atomic(path, true, |w| {
        mat.write_to(crate::io::mat::Compression::None, w)
            .map_err(std::io::Error::other)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::stats::{dead_markers, missing_fraction};

    fn short() -> Demo {
        generate(&DemoConfig {
            seconds: 20.0,
            ..DemoConfig::default()
        })
    }

    #[test]
    fn same_seed_same_recording() {
        let a = short();
        let b = short();
        assert_eq!(
            a.recording.positions_mm().len(),
            b.recording.positions_mm().len()
        );
        assert!(
            a.truth
                .positions_mm()
                .iter()
                .zip(b.truth.positions_mm())
                .all(|(p, q)| p == q)
        );
        assert_eq!(a.events.gaps, b.events.gaps);
    }

    #[test]
    fn rigid_bodies_are_rigid_to_about_a_millimetre() {
        let d = short();
        let model = crate::model::MarkerModel::audiomaze32();
        for body in &model.rigid_bodies {
            let (a, b) = (body.markers[0], body.markers[1]);
            let dist: Vec<f64> = (0..d.truth.frames())
                .map(|f| {
                    let p = d.truth.position_mm(f, a).unwrap();
                    let q = d.truth.position_mm(f, b).unwrap();
                    (0..3)
                        .map(|k| (p[k] as f64 - q[k] as f64).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            let mean = dist.iter().sum::<f64>() / dist.len() as f64;
            let sd =
                (dist.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / dist.len() as f64).sqrt();
            assert!(
                sd < 1.5,
                "{}: inter-marker distance sd {sd:.2} mm",
                body.name
            );
            assert!(
                sd > 0.1,
                "{}: soft tissue jitter missing ({sd:.3} mm)",
                body.name
            );
        }
        // A knee is not rigid with the foot.
        let knee = MarkerIndex(21);
        let heel = MarkerIndex(22);
        let dist: Vec<f64> = (0..d.truth.frames())
            .map(|f| {
                let p = d.truth.position_mm(f, knee).unwrap();
                let q = d.truth.position_mm(f, heel).unwrap();
                (0..3)
                    .map(|k| (p[k] as f64 - q[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let spread = dist.iter().cloned().fold(f64::MIN, f64::max)
            - dist.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            spread > 20.0,
            "knee-heel distance varies by only {spread:.1} mm"
        );
    }

    #[test]
    fn occlusions_jumps_and_dead_knee() {
        let d = short();
        let rec = &d.recording;
        assert_eq!(rec.frames(), 20 * 480);
        assert_eq!(dead_markers(rec, 0.1), vec![MarkerIndex(21)]);
        let all: Vec<MarkerIndex> = (0..32).map(MarkerIndex).collect();
        let miss = missing_fraction(rec, &all);
        assert!(
            miss > 1.0 / 32.0 + 0.01 && miss < 0.4,
            "missing fraction {miss}"
        );
        let lens: Vec<usize> = d.events.gaps.iter().map(|g| g.frames).collect();
        assert!(lens.iter().any(|&l| l <= 5), "short gaps");
        assert!(
            lens.iter().any(|&l| l as f64 >= 480.0),
            "gaps of a second or more"
        );
        assert!(!d.events.jumps.is_empty());
        // Hands lose more than heads (over two minutes: a head may be hidden for seconds).
        let long = generate(&DemoConfig {
            seconds: 120.0,
            ..DemoConfig::default()
        });
        let frac = |ms: std::ops::Range<usize>| {
            missing_fraction(&long.recording, &ms.map(MarkerIndex).collect::<Vec<_>>())
        };
        assert!(
            frac(15..20) > frac(0..7),
            "hand {} head {}",
            frac(15..20),
            frac(0..7)
        );
        // A jump shows in the observation and not in the truth.
        let j = &d.events.jumps[0];
        let f = j.start_frame;
        let m = MarkerIndex(j.marker - 1);
        if let Some(p) = rec.position_mm(f, m) {
            let t = d.truth.position_mm(f, m).unwrap();
            let dist = (0..3).map(|k| (p[k] - t[k]).powi(2)).sum::<f32>().sqrt();
            assert!(dist > 70.0, "jump of {dist} mm");
        }
    }

    #[test]
    fn walks_in_the_room_with_the_requested_up_axis() {
        for up in [
            SignedAxis::PLUS_Y,
            SignedAxis::PLUS_Z,
            SignedAxis {
                axis: Axis::X,
                positive: false,
            },
        ] {
            let d = generate(&DemoConfig {
                seconds: 10.0,
                up,
                ..DemoConfig::default()
            });
            let est = crate::model::axes::detect_up_from_cloud(&d.truth).unwrap();
            assert_eq!(est.up, up);
            let k = up.axis.index();
            for p in d.truth.positions_mm() {
                let h = if up.positive { p[k] } else { -p[k] };
                assert!((-5.0..2000.0).contains(&h), "height {h}");
                for (j, v) in p.iter().enumerate() {
                    if j != k {
                        assert!(v.abs() < 3400.0, "outside the room: {v}");
                    }
                }
            }
        }
    }
}
