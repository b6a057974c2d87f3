//! Tracking a face that moves (docs/moving.md): each step's face into the
//! estimators of its motion (its plane, and its sliding along each sheet's
//! line from the stripe's end points), and what the laws add from them:
//! the feed-forward (`servo.motion.feedforward`) and the centring goal
//! term (`servo.goal.centre_on_face`). Fixed-size state: it runs inside
//! reachd's loop.

use super::config::{Centring, MotionConfig};
use super::measure::{Checked, Measurement};
use super::output::FaceReady;
use crate::control::CameraTwist;
use crate::face_motion::{Estimate, FaceMotion, FaceSample, Sliding, Update};
use crate::face_spin::{self, Spin, SpinSample};
use crate::sheet::LightSheet;
use ipc_types::{FaceMotionStatus, MAX_SHEETS};
use nalgebra::{Matrix2, Matrix3, UnitQuaternion, Vector2, Vector3};

/// What tracking adds to a step's twist.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Tracking {
    /// The face's estimated motion, as the camera twist that keeps the
    /// face where it is in the camera (with feed-forward on and the
    /// estimate settled): along the normal, turning with it, and sliding
    /// with it where that is observed and the face is to be centred.
    pub feedforward: Option<CameraTwist>,
    /// The centring term, camera frame, m/s (zero unless centring).
    pub centring_m_s: Vector3<f64>,
    /// While centring: the point the lines cross at (camera frame), whose
    /// velocity along the face the feed-forward's sliding is (and, centring
    /// the crossing, the centring term too). The camera centre moves at that
    /// less ω × X: the step takes that out (docs/moving.md, "Centring").
    pub centred_point: Option<Vector3<f64>>,
    /// What centring drives (how the step treats `centred_point`).
    pub centring: Centring,
    /// The camera's dither about the face's normal (camera frame, rad/s),
    /// about the camera centre: added to the twist after the centring's
    /// `ω × X` is taken out (docs/moving.md, "The turn about the normal").
    pub dither_w: Vector3<f64>,
    /// The status of both.
    pub status: FaceMotionStatus,
}

/// The estimators and what they add.
#[derive(Debug, Clone)]
pub(super) struct Tracker {
    plane: FaceMotion,
    sliding: Sliding,
    spin: Spin,
    config: MotionConfig,
    /// `servo.goal.centre_on_face`.
    centre: bool,
    /// `servo.goal.centring`.
    centring: Centring,
    /// The centring gain, per second (λ_t).
    gain: f64,
    status: FaceMotionStatus,
}

/// The closest points of the lines p₁ + s d₁ and p₂ + t d₂ (unit
/// directions): (s, t); `None` for lines nearly parallel.
fn closest_points(
    p1: &Vector3<f64>,
    d1: &Vector3<f64>,
    p2: &Vector3<f64>,
    d2: &Vector3<f64>,
) -> Option<(f64, f64)> {
    let b = d1.dot(d2);
    let det = 1.0 - b * b;
    if det < 1e-6 {
        return None;
    }
    let w = p1 - p2;
    let (d, e) = (d1.dot(&w), d2.dot(&w));
    Some(((b * e - d) / det, (e - b * d) / det))
}

/// Where the sheets' lines would cross on a face of normal `n` (camera
/// frame, unit, away from the camera) at distance `r`, as
/// [`Tracker::reference`] finds it on a measured face: the sheets' planes
/// and the face's meet there (one sheet: its line's point nearest the
/// optical axis). `None` when the planes nearly share a line.
pub(super) fn crossing_on_plane(
    sheets: &[LightSheet],
    n: &Vector3<f64>,
    r: f64,
) -> Option<Vector3<f64>> {
    match sheets {
        [a, b, ..] => {
            let m =
                Matrix3::from_rows(&[a.normal.transpose(), b.normal.transpose(), n.transpose()]);
            let x = m.try_inverse()? * Vector3::new(a.z0, b.z0, r);
            x.iter().all(|v| v.is_finite()).then_some(x)
        }
        [a] => {
            // The line where the sheet meets the face: its point nearest the
            // camera centre, then the point nearest the optical axis.
            let d = a.normal.cross(n).try_normalize(1e-9)?;
            let g = Matrix2::new(
                a.normal.norm_squared(),
                a.normal.dot(n),
                a.normal.dot(n),
                n.norm_squared(),
            );
            let k = g.try_inverse()? * Vector2::new(a.z0, r);
            let p = a.normal * k[0] + n * k[1];
            let (s, _) = closest_points(&p, &d, &Vector3::zeros(), &Vector3::z())?;
            Some(p + d * s)
        }
        [] => None,
    }
}

/// The velocity in the lines' plane whose component along each line is
/// what that line asks for (the lines need not be perpendicular; nearly
/// parallel ones fall back to the first).
fn in_plane(directions: &[Vector3<f64>], along: &[f64]) -> Vector3<f64> {
    match (directions, along) {
        ([l1, l2, ..], [a1, a2, ..]) => {
            let g = Matrix2::new(1.0, l1.dot(l2), l1.dot(l2), 1.0);
            match g.try_inverse().filter(|_| g.determinant() > 0.1) {
                Some(gi) => {
                    let a = gi * Vector2::new(*a1, *a2);
                    l1 * a[0] + l2 * a[1]
                }
                None => l1 * *a1,
            }
        }
        ([l1, ..], [a1, ..]) => l1 * *a1,
        _ => Vector3::zeros(),
    }
}

impl Tracker {
    pub fn new(config: MotionConfig, centre: bool, centring: Centring, gain: f64) -> Self {
        Self {
            plane: FaceMotion::new(config.filter()),
            sliding: Sliding::new(config.filter()),
            spin: Spin::new(config.spin()),
            config,
            centre,
            centring,
            gain,
            status: FaceMotionStatus::default(),
        }
    }

    /// Whether the goal centres the camera centre on the face
    /// (`servo.goal.centre_on_face`, `servo.goal.centring = "camera"`).
    pub fn centres_camera(&self) -> bool {
        self.centre && self.config.estimate && self.centring == Centring::Camera
    }

    /// Whether a pixel of a stripe's end is inside the image by the margin:
    /// an end there is where the face ends, not where the image does.
    fn on_edge(&self, px: &Vector2<f64>) -> bool {
        let [w, h] = self.config.image_size_px;
        let m = self.config.edge_margin_px;
        w > 0
            && h > 0
            && px.x > m
            && px.y > m
            && px.x < f64::from(w) - 1.0 - m
            && px.y < f64::from(h) - 1.0 - m
    }

    /// Where the sheets' lines cross on the face (one sheet: the line's
    /// point nearest the optical axis), camera frame: the point centring
    /// puts at the face's centre.
    fn reference(m: &Measurement, sheets: usize) -> Option<Vector3<f64>> {
        let line = |s: usize| {
            let [a, b] = m.ends[s];
            let d = (b - a).try_normalize(1e-9)?;
            Some((0.5 * (a + b), d))
        };
        let (p1, d1) = line(0)?;
        let (s, _) = if sheets >= 2 {
            let (p2, d2) = line(1)?;
            closest_points(&p1, &d1, &p2, &d2)?
        } else {
            closest_points(&p1, &d1, &Vector3::zeros(), &Vector3::z())?
        };
        Some(p1 + d1 * s)
    }

    /// How fast the crossing X moves in the camera frame (camera frame,
    /// m/s): X is where the sheets meet the face, so it moves as the face's
    /// plane moves relative to the camera, `ṙ = u − n_Wᵀ R v_C` and
    /// `ṅ_C = Rᵀ (Ω_⊥ × n_W) − ω_C × n_C` (the face's motion as estimated,
    /// none before it settles). Not sliding: the sliding channels take it
    /// out with the rest of the camera's own motion.
    fn crossing_rate(
        head: &[LightSheet],
        face: &FaceReady,
        r_wc: &UnitQuaternion<f64>,
        (v_c, w_c): (&Vector3<f64>, &Vector3<f64>),
        estimate: Option<&Estimate>,
    ) -> Vector3<f64> {
        // A millisecond's step of the plane: the crossing's rate by a
        // difference of the exact crossing (a function of the plane only).
        const H: f64 = 1e-3;
        let n = face.normal_c.normalize();
        let n_w = r_wc * n;
        let (u, omega) = estimate.map_or((0.0, Vector3::zeros()), |e| {
            (e.normal_velocity_m_s, e.angular_velocity_rad_s)
        });
        let r_rate = u - n_w.dot(&(r_wc * v_c));
        let n_rate = r_wc.inverse() * omega.cross(&n_w) - w_c.cross(&n);
        let r = face.distance_m;
        match (
            crossing_on_plane(head, &n, r),
            crossing_on_plane(head, &(n + n_rate * H).normalize(), r + r_rate * H),
        ) {
            (Some(a), Some(b)) => (b - a) / H,
            _ => Vector3::zeros(),
        }
    }

    /// One step on the face the face stage found. `goal_crossing`: where
    /// the lines will cross at the goal, relative to the camera centre
    /// there, in this camera's orientation (camera frame; docs/moving.md,
    /// "Centring"), for the centring term.
    pub fn step(
        &mut self,
        checked: &Checked<'_>,
        face: &FaceReady,
        m: &Measurement,
        head: &[LightSheet],
        goal_crossing: Option<&Vector3<f64>>,
    ) -> Tracking {
        let sheets = head.len();
        if !self.config.estimate {
            return Tracking {
                feedforward: None,
                centring_m_s: Vector3::zeros(),
                centred_point: None,
                centring: self.centring,
                dither_w: Vector3::zeros(),
                status: self.status,
            };
        }
        let time = checked.time_s;
        let r_wc = checked.orientation;
        let cfg = self.config;
        let n_w = face.normal_w;
        // The camera's own motion, world frame (the robot's report).
        let twist = &checked.robot.twist_in_camera;
        let (v_c, w_c) = (
            Vector3::from(twist.linear_m_s),
            Vector3::from(twist.angular_rad_s),
        );
        let seen = FaceSample {
            time_s: time,
            normal_w: face.seen_normal_w,
            normal_age_s: face.seen_age_s,
            distance_m: face.distance_m,
            camera_rate_m_s: n_w.dot(&(r_wc * v_c)),
        };
        let update = self
            .plane
            .update(&seen, cfg.distance_std_m, cfg.normal_std_rad);
        if self.plane.changed_pace() {
            self.sliding.change_pace(time);
        }
        let estimate = self.plane.estimate();
        let plane = estimate.filter(|_| cfg.feedforward && update != Update::Refused);

        // Sliding along each line whose two ends lie on the face's edges,
        // relative to the reference point the camera carries.
        let reference = Self::reference(m, sheets);
        let reference_velocity = reference.map(|x| {
            let own = Self::crossing_rate(head, face, &r_wc, (&v_c, &w_c), estimate.as_ref());
            r_wc * (v_c + w_c.cross(&x) + own)
        });
        // Per observed line: its direction, the face's velocity along it,
        // and the chord centre's offset ahead of the reference.
        let mut dirs = [Vector3::zeros(); MAX_SHEETS];
        let mut rates = [0.0; MAX_SHEETS];
        let mut observed = 0usize;
        // Per line whose chord centre is tracked: its direction and offset.
        let mut placed_dirs = [Vector3::zeros(); MAX_SHEETS];
        let mut placed_offsets = [0.0; MAX_SHEETS];
        let mut placed = 0usize;
        let mut mask = 0u32;
        let mut spin_samples = [None; MAX_SHEETS];
        self.status.sliding_rate_m_s = [0.0; MAX_SHEETS];
        self.status.sliding_rate_std_m_s = [0.0; MAX_SHEETS];
        self.status.centre_offset_m = [0.0; MAX_SHEETS];
        for s in 0..sheets {
            let [a, b] = m.ends[s];
            let [pa, pb] = m.ends_px[s];
            let ends_on_edges = self.on_edge(&pa) && self.on_edge(&pb);
            let mut chord = None;
            if let (true, Some(x), Some(vx)) = (ends_on_edges, reference, reference_velocity) {
                let u = self.sliding.update(
                    s,
                    time,
                    &(r_wc * (b - a)),
                    &(r_wc * (0.5 * (a + b) - x)),
                    &vx,
                    cfg.slide_std_m,
                );
                if u != Update::Unbounded && u != Update::Refused {
                    chord = Some((b - a).norm());
                }
            }
            spin_samples[s] = Some(SpinSample {
                direction_w: r_wc * m.directions[s],
                chord_m: chord,
            });
            // Centring needs only where the chord's centre is, from the
            // first sample on; the feed-forward waits for the rate.
            if let Some((d, x)) = self.sliding.position(s, time) {
                placed_dirs[placed] = d;
                placed_offsets[placed] = x;
                self.status.centre_offset_m[s] = x;
                placed += 1;
            }
            let Some(slide) = self.sliding.estimate(s, time) else {
                continue;
            };
            mask |= 1 << s;
            self.status.sliding_rate_m_s[s] = slide.rate_m_s;
            self.status.sliding_rate_std_m_s[s] = slide.rate_std_m_s;
            dirs[observed] = slide.direction;
            rates[observed] = slide.rate_m_s;
            observed += 1;
        }

        // The face's turning about its normal, from the chords' lengths
        // and the lines' own turning on the face.
        let spins = cfg.spins();
        let spin = if spins {
            self.spin.step(time, &n_w, &spin_samples);
            self.spin.estimate()
        } else {
            None
        };
        let spin_w = spin.map_or_else(Vector3::zeros, |e| n_w * e.rate_rad_s);
        let to_camera = r_wc.inverse();
        let dither_w = if spins {
            to_camera * (n_w * face_spin::dither(time, cfg.spin_dither_rad_s, cfg.spin_dither_hz))
        } else {
            Vector3::zeros()
        };
        let dirs = &dirs[..observed];
        let slide_w = if self.centre && cfg.feedforward {
            in_plane(dirs, &rates[..observed])
        } else {
            Vector3::zeros()
        };
        // Centring moves the camera centre straight to where it will be
        // when the lines cross on the face's centre: that is the centre's
        // offset ahead of X plus how far X lies from where it will lie
        // relative to the camera there, along each observed line.
        let centring_m_s = if self.centre {
            let lever = match (self.centring, reference, goal_crossing) {
                (Centring::Camera, Some(x), Some(g)) => r_wc * (x - g),
                _ => Vector3::zeros(),
            };
            let mut ahead = [0.0; MAX_SHEETS];
            for (k, a) in ahead.iter_mut().enumerate().take(placed) {
                *a = placed_offsets[k] + placed_dirs[k].dot(&lever);
            }
            to_camera * (in_plane(&placed_dirs[..placed], &ahead[..placed]) * self.gain)
        } else {
            Vector3::zeros()
        };
        let feedforward = plane.map(|e: Estimate| {
            if cfg.feedforward_normal {
                CameraTwist {
                    v: to_camera * (e.normal * e.normal_velocity_m_s + slide_w),
                    w: to_camera * (e.angular_velocity_rad_s + spin_w),
                }
            } else {
                CameraTwist {
                    v: to_camera * slide_w,
                    w: Vector3::zeros(),
                }
            }
        });

        let s = &mut self.status;
        s.rejected = self.plane.rejected() + self.sliding.rejected() + self.spin.rejected();
        s.resets = self.plane.resets() + self.sliding.resets() + self.spin.resets();
        s.settled = u32::from(estimate.is_some());
        s.sliding_observable = mask;
        let (v, sd, w, sw) = estimate.map_or((0.0, 0.0, Vector3::zeros(), [0.0; 2]), |e| {
            (
                e.normal_velocity_m_s,
                e.normal_velocity_std_m_s,
                e.angular_velocity_rad_s,
                e.angular_velocity_std_rad_s,
            )
        });
        s.normal_velocity_m_s = v;
        s.normal_velocity_std_m_s = sd;
        s.angular_velocity_rad_s = w.into();
        s.angular_velocity_std_rad_s = sw;
        (s.spin_rad_s, s.spin_std_rad_s) = spin.map_or((0.0, 0.0), |e| (e.rate_rad_s, e.std_rad_s));
        let shown = feedforward.unwrap_or_else(CameraTwist::zero);
        s.feedforward_v_m_s = shown.v.into();
        s.feedforward_w_rad_s = shown.w.into();
        s.centring_v_m_s = centring_m_s.into();
        Tracking {
            feedforward,
            centring_m_s,
            centred_point: reference.filter(|_| match self.centring {
                Centring::Camera => self.centre && observed > 0,
                Centring::Crossing => self.centre && placed > 0,
            }),
            centring: self.centring,
            dither_w,
            status: *s,
        }
    }

    /// A normal the estimator saw `age_s` ago (its mean age), as the face
    /// is now: turned on by the face's estimated rotation over that lag,
    /// and the lag the filter is to model. The lag counts only up to
    /// `max_gap_s`: a longer memory (a face taken to stand still) is taken
    /// as it is, since turning it on by a rate over seconds would turn it
    /// by that rate's noise times seconds. The normal is turned only when
    /// the rotation is estimated and fed forward (the plain law sees the
    /// face as the estimator does).
    pub fn seen_now(&self, normal_w: &Vector3<f64>, age_s: f64) -> (Vector3<f64>, f64) {
        let cfg = &self.config;
        let lag_s = if age_s <= cfg.max_gap_s { age_s } else { 0.0 };
        let turning = cfg.estimate && cfg.feedforward && cfg.feedforward_normal;
        match self.plane.estimate().filter(|_| turning) {
            Some(e) => (
                UnitQuaternion::from_scaled_axis(e.angular_velocity_rad_s * lag_s) * normal_w,
                lag_s,
            ),
            None => (*normal_w, lag_s),
        }
    }

    /// Whether the face outruns the robot: the feed-forward alone needs
    /// more than `reach_margin` of the limits. If so the step halts as
    /// `Unreachable`, which is counted; the status to report then.
    pub fn outruns(
        &mut self,
        feedforward: &CameraTwist,
        v_max: f64,
        w_max: f64,
    ) -> Option<FaceMotionStatus> {
        let margin = self.config.reach_margin;
        let outruns =
            feedforward.v.norm() > margin * v_max || feedforward.w.norm() > margin * w_max;
        outruns.then(|| {
            self.status.unreachable_steps += 1;
            self.status
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossing_lines_meet_where_both_pass() {
        let x = Vector3::new(0.1, -0.2, 0.5);
        let d1 = Vector3::new(1.0, 0.1, 0.0).normalize();
        let d2 = Vector3::new(-0.2, 1.0, 0.3).normalize();
        let (p1, p2) = (x + d1 * 0.3, x - d2 * 0.7);
        let (s, t) = closest_points(&p1, &d1, &p2, &d2).unwrap();
        assert!((p1 + d1 * s - x).norm() < 1e-12);
        assert!((p2 + d2 * t - x).norm() < 1e-12);
        assert!(closest_points(&p1, &d1, &p2, &d1).is_none());
    }
}
