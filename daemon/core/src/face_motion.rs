//! The face's motion, estimated from the stripe (issue 26; the method is in
//! `docs/moving.md`). Each step the servo knows the face in the camera
//! frame (its normal and distance) and the camera's own motion from the
//! robot. [`FaceMotion`] estimates the face's distance from the camera
//! centre and its velocity there along its normal (the camera's own
//! velocity along the normal is a known input), and the normal's angular
//! velocity `Ω ⟂ n`. [`Sliding`] estimates the face's sliding along each
//! sheet's line from the stripe's ends where they lie on the face's edges
//! (the plane does not change when the face slides within it).
//!
//! Every channel is a position, its rate and its acceleration (constant
//! acceleration, white jerk): the distance, the normal's two tangent
//! angles about a basis carried with the estimate, and each sheet's
//! sliding. Fixed-size state, no allocation: it runs inside reachd's loop.

use ipc_types::MAX_SHEETS;
use nalgebra::{Matrix3, Unit, UnitQuaternion, Vector3};

/// The filter's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaceMotionConfig {
    /// White-jerk density of the distance and of the sliding, m/s^(5/2)
    /// (how far from constant acceleration the face may move).
    pub jerk_m_s3: f64,
    /// The same for the normal's angles, rad/s^(5/2).
    pub angular_jerk_rad_s3: f64,
    /// An innovation whose normalised square (χ² with three degrees of
    /// freedom) exceeds this is implausible: the measurement is rejected.
    pub gate_chi2: f64,
    /// This many implausible measurements in a row reset the filter: the
    /// face jumped (stopped dead, reversed, or another face is in view).
    pub reset_after: u32,
    /// Before this many updates since (re)start the estimate is not
    /// reported, nor before its rate's variance is within 4× of the
    /// steady one's (docs/moving.md, "Settling").
    pub settle_updates: u32,
    /// A measurement this long after the last one starts the filter again
    /// (the face was out of view: its motion since is not known), seconds.
    pub max_gap_s: f64,
}

/// The default white-jerk densities (docs/moving.md, "Why constant
/// acceleration": how they were tuned).
pub const JERK_M_S3: f64 = 1.0;
/// The same for the normal's angles.
pub const JERK_RAD_S3: f64 = 1.0;

impl Default for FaceMotionConfig {
    fn default() -> Self {
        Self {
            // A conveyor's or a second robot's part: nearly constant
            // velocity; a stop or a start is a jump the gate resets on.
            jerk_m_s3: JERK_M_S3,
            angular_jerk_rad_s3: JERK_RAD_S3,
            // χ²(3) exceeds 30.7 with probability 10⁻⁶.
            gate_chi2: 30.7,
            reset_after: 3,
            settle_updates: 20,
            max_gap_s: 0.1,
        }
    }
}

/// The gate's verdict on a measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    Plausible,
    /// Implausible: left out.
    Rejected,
    /// Implausible [`FaceMotionConfig::reset_after`] times in a row: start again.
    Reset,
}

impl FaceMotionConfig {
    /// Judges an innovation's normalised square (NaN is implausible), with
    /// the bookkeeping both filters share: the run of implausible ones so
    /// far (`in_a_row`), and the counts of rejections and resets.
    fn judge(
        &self,
        chi2: f64,
        in_a_row: &mut u32,
        rejected: &mut u64,
        resets: &mut u64,
    ) -> Verdict {
        if chi2 <= self.gate_chi2 {
            *in_a_row = 0;
            return Verdict::Plausible;
        }
        *rejected += 1;
        *in_a_row += 1;
        if *in_a_row >= self.reset_after {
            *resets += 1;
            Verdict::Reset
        } else {
            Verdict::Rejected
        }
    }
}

/// One channel: a position, its rate and its acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Channel {
    x: Vector3<f64>,
    p: Matrix3<f64>,
    /// The covariance of a channel that was never restarted and started
    /// knowing its state, propagated alongside with the same steps and
    /// measurements: what `p` tends to.
    /// A (re)started channel's rate is used once its variance is within
    /// [`SETTLED_VAR_RATIO`] of this one's (see [`Channel::settled`]).
    steady: Matrix3<f64>,
}

/// A rate is used once its variance is within this factor of the steady
/// one's (its deviation within twice).
const SETTLED_VAR_RATIO: f64 = 4.0;

impl Channel {
    fn start(value: f64, value_var: f64, rate_var: f64, accel_var: f64) -> Self {
        Self {
            x: Vector3::new(value, 0.0, 0.0),
            p: Matrix3::from_diagonal(&Vector3::new(value_var, rate_var, accel_var)),
            // As if the state were known exactly at the start: it grows
            // with the process noise towards the steady covariance from
            // below, as `p` shrinks towards it from above.
            steady: Matrix3::zeros(),
        }
    }

    /// Starts again from `value`, keeping the steady covariance.
    fn restarted(&self, value: f64, value_var: f64, rate_var: f64, accel_var: f64) -> Self {
        Self {
            steady: self.steady,
            ..Self::start(value, value_var, rate_var, accel_var)
        }
    }

    /// Moved to `value` (a jump of the position alone), the rate and the
    /// acceleration kept with their covariance.
    fn repositioned(&self, value: f64, value_var: f64) -> Self {
        let mut c = *self;
        c.x[0] = value;
        for k in 1..3 {
            c.p[(0, k)] = 0.0;
            c.p[(k, 0)] = 0.0;
        }
        c.p[(0, 0)] = value_var;
        c
    }

    /// Takes a fast twin's state with its covariance (see
    /// [`PACE_JERK_FACTOR`]), and sets the twin to go on from it.
    fn take(&mut self, fast: &mut Self) {
        self.x = fast.x;
        self.p = fast.p;
        *fast = *self;
    }

    /// Whether the face changed its pace: the fast twin's rate has been
    /// away from this channel's by more than [`PACE_CHI2`] times the twin's
    /// rate variance for [`PACE_RUN`] samples in a row (counted in `run`,
    /// which starts again then), on a `settled` channel.
    fn outpaced(&self, fast: &Self, settled: bool, run: &mut u32) -> bool {
        let gap = fast.x[1] - self.x[1];
        if settled && gap * gap > PACE_CHI2 * fast.p[(1, 1)] {
            *run += 1;
        } else {
            *run = 0;
        }
        let outpaced = *run >= PACE_RUN;
        if outpaced {
            *run = 0;
        }
        outpaced
    }

    /// Whether the rate has been measured about as well as it will be.
    fn settled(&self) -> bool {
        self.p[(1, 1)] <= SETTLED_VAR_RATIO * self.steady[(1, 1)]
    }

    /// Constant acceleration over `dt` with white jerk of density `q`; the
    /// position also moves at `−input` (the observer's own known motion:
    /// the position is measured relative to it).
    fn predict(&mut self, dt: f64, q: f64, input: f64) {
        let h = 0.5 * dt * dt;
        let f = Matrix3::new(1.0, dt, h, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let (d2, d3, d4, d5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
        let qm = Matrix3::new(
            d5 / 20.0,
            d4 / 8.0,
            d3 / 6.0,
            d4 / 8.0,
            d3 / 3.0,
            d2 / 2.0,
            d3 / 6.0,
            d2 / 2.0,
            dt,
        ) * (q * q);
        self.x = f * self.x;
        self.x[0] -= input * dt;
        self.p = f * self.p * f.transpose() + qm;
        self.steady = f * self.steady * f.transpose() + qm;
    }

    /// The innovation of a measurement of the position `lag` seconds ago
    /// (`x₀ − lag x₁ + lag²/2 x₂`), its variance and the measurement's
    /// variance; with that row.
    fn innovation(&self, z: f64, r: f64, lag: f64) -> Innovation {
        let h = Vector3::new(1.0, -lag, 0.5 * lag * lag);
        let ph = self.p * h;
        Innovation {
            y: z - h.dot(&self.x),
            s: h.dot(&ph) + r,
            r,
            h,
        }
    }

    fn update(&mut self, i: Innovation) {
        let ph = self.p * i.h;
        let k = ph / i.s;
        self.x += k * i.y;
        self.p -= k * ph.transpose();
        let sh = self.steady * i.h;
        self.steady -= sh * sh.transpose() / (i.h.dot(&sh) + i.r);
        // Keep them symmetric against rounding.
        self.p = 0.5 * (self.p + self.p.transpose());
        self.steady = 0.5 * (self.steady + self.steady.transpose());
    }
}

/// A measurement's innovation `y`, its variance `s`, the measurement's own
/// variance `r`, and the measurement row `h`.
#[derive(Debug, Clone, Copy)]
struct Innovation {
    y: f64,
    s: f64,
    r: f64,
    h: Vector3<f64>,
}

/// What an update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Update {
    /// The first measurement (or the first after [`FaceMotion::clear`]).
    Started,
    /// Folded in.
    Updated,
    /// The innovation failed the gate: the measurement was left out
    /// (counted in [`FaceMotion::rejected`]).
    Rejected,
    /// The innovation failed the gate [`FaceMotionConfig::reset_after`]
    /// times in a row: the filter started again from this measurement
    /// (counted in [`FaceMotion::resets`]).
    Reset,
    /// A measurement that is not finite, or a time that does not advance:
    /// ignored.
    Refused,
    /// A chord whose length changes too fast to end on the face's edges
    /// ([`CHORD_RATE_LIMIT_M_S`]): left out, not counted as rejected.
    Unbounded,
}

/// The face's plane and its motion, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The normal (unit, pointing away from the camera).
    pub normal: Vector3<f64>,
    /// The face's distance from the camera centre at the last update, m.
    pub distance_m: f64,
    /// The face's velocity along its normal at the camera centre,
    /// `n_wᵀ V(c)`, m/s (negative: coming at the camera).
    pub normal_velocity_m_s: f64,
    /// Its standard deviation, m/s.
    pub normal_velocity_std_m_s: f64,
    /// The normal's angular velocity (perpendicular to it), rad/s; zero
    /// until the tilts' rates have settled.
    pub angular_velocity_rad_s: Vector3<f64>,
    /// The standard deviation of each of its two components, rad/s.
    pub angular_velocity_std_rad_s: [f64; 2],
    /// Whether the face's sliding within its plane is estimated (never by
    /// this filter: the plane does not change when the face slides).
    pub sliding_observable: bool,
}

/// One measurement of the face.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaceSample {
    /// When, seconds.
    pub time_s: f64,
    /// The normal in the world (any length), as it was `normal_age_s`
    /// before `time_s`: the normal estimator's lag, the mean age of the
    /// directions it averages (docs/moving.md, "The normal's lag").
    pub normal_w: Vector3<f64>,
    /// That lag, seconds.
    pub normal_age_s: f64,
    /// The face's distance from the camera centre at `time_s`, m.
    pub distance_m: f64,
    /// The camera centre's own velocity along the normal (`n_wᵀ ċ`, from
    /// the robot), which moves the distance too, m/s.
    pub camera_rate_m_s: f64,
}

/// The filter.
#[derive(Debug, Clone, PartialEq)]
pub struct FaceMotion {
    config: FaceMotionConfig,
    /// The normal the tangent angles are measured from.
    anchor: Unit<Vector3<f64>>,
    /// Its tangent basis.
    basis: (Vector3<f64>, Vector3<f64>),
    offset: Channel,
    tilt: [Channel; 2],
    /// The channels at [`PACE_JERK_FACTOR`] times their jerk densities:
    /// they follow a change of pace within milliseconds. On a settled
    /// filter's reset (the face started, stopped or turned back) the
    /// channels take their state and go on, rather than start again and
    /// wait to settle.
    fast_offset: Channel,
    fast_tilt: [Channel; 2],
    /// Samples in a row the distance's two rates disagreed (see
    /// [`PACE_CHI2`]).
    pace_run: u32,
    /// The channels took the fast ones' state since the last restart.
    paced: bool,
    /// The fast channels took the last measurement (a face that jumped
    /// is rejected by them too: the filter then starts again).
    fast_followed: bool,
    /// The last update took the fast channels' state (a change of pace).
    changed_pace: bool,
    /// Until then the channels follow the fast ones, s.
    follow_until_s: f64,
    time_s: f64,
    started: bool,
    updates: u32,
    in_a_row: u32,
    rejected: u64,
    resets: u64,
}

/// The intrinsics estimator's tangent basis of a normal, as two vectors.
fn tangent_basis(n: &Unit<Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let b = crate::intrinsics::model::tangent_basis(n);
    (b.column(0).into(), b.column(1).into())
}

/// The rate and acceleration variances a (re)started filter assumes: a
/// face moving at up to about 0.3 m/s, or turning at 0.5 rad/s, and
/// accelerating at up to about 1 m/s² or 1 rad/s².
const START_RATE_VAR: f64 = 0.1;
const START_ANGULAR_RATE_VAR: f64 = 0.25;
const START_ACCEL_VAR: f64 = 1.0;

impl FaceMotion {
    /// A filter with no measurement yet.
    #[must_use]
    pub fn new(config: FaceMotionConfig) -> Self {
        let anchor = Vector3::z_axis();
        Self {
            config,
            anchor,
            basis: tangent_basis(&anchor),
            offset: Channel::start(0.0, 1.0, START_RATE_VAR, START_ACCEL_VAR),
            tilt: [Channel::start(0.0, 1.0, START_ANGULAR_RATE_VAR, START_ACCEL_VAR); 2],
            fast_offset: Channel::start(0.0, 1.0, START_RATE_VAR, START_ACCEL_VAR),
            fast_tilt: [Channel::start(0.0, 1.0, START_ANGULAR_RATE_VAR, START_ACCEL_VAR); 2],
            pace_run: 0,
            paced: false,
            fast_followed: false,
            changed_pace: false,
            follow_until_s: f64::NEG_INFINITY,
            time_s: 0.0,
            started: false,
            updates: 0,
            in_a_row: 0,
            rejected: 0,
            resets: 0,
        }
    }

    /// Forgets everything but the count of resets (the face was lost).
    pub fn clear(&mut self) {
        self.started = false;
        self.updates = 0;
    }

    /// The configuration.
    #[must_use]
    pub const fn config(&self) -> &FaceMotionConfig {
        &self.config
    }

    /// Resets so far.
    #[must_use]
    pub const fn resets(&self) -> u64 {
        self.resets
    }

    /// Measurements rejected by the gate so far (resets included).
    #[must_use]
    pub const fn rejected(&self) -> u64 {
        self.rejected
    }

    fn restart(&mut self, time_s: f64, n: Unit<Vector3<f64>>, d: f64, var_d: f64, var_n: f64) {
        self.anchor = n;
        self.basis = tangent_basis(&n);
        self.offset = self
            .offset
            .restarted(d, var_d, START_RATE_VAR, START_ACCEL_VAR);
        for c in &mut self.tilt {
            *c = c.restarted(0.0, var_n, START_ANGULAR_RATE_VAR, START_ACCEL_VAR);
        }
        self.fast_offset = self.offset;
        self.fast_tilt = self.tilt;
        self.pace_run = 0;
        self.paced = false;
        self.fast_followed = false;
        self.follow_until_s = f64::NEG_INFINITY;
        self.time_s = time_s;
        self.started = true;
        self.updates = 1;
        self.in_a_row = 0;
    }

    /// Folds in one measurement of the face, with its standard deviations:
    /// `std_d_m` of the distance, `std_n_rad` of the normal's angle about
    /// each tangent axis.
    pub fn update(&mut self, m: &FaceSample, std_d_m: f64, std_n_rad: f64) -> Update {
        let FaceSample {
            time_s,
            normal_w: n_w,
            normal_age_s,
            distance_m: d_w,
            camera_rate_m_s,
        } = *m;
        let finite = time_s.is_finite()
            && normal_age_s.is_finite()
            && normal_age_s >= 0.0
            && d_w.is_finite()
            && camera_rate_m_s.is_finite()
            && n_w.iter().all(|v| v.is_finite())
            && std_d_m.is_finite()
            && std_n_rad.is_finite()
            && std_d_m > 0.0
            && std_n_rad > 0.0;
        let Some(n) = Unit::try_new(n_w, 1e-9).filter(|_| finite) else {
            return Update::Refused;
        };
        let (var_d, var_n) = (std_d_m * std_d_m, std_n_rad * std_n_rad);
        self.changed_pace = false;
        if !self.started {
            self.restart(time_s, n, d_w, var_d, var_n);
            return Update::Started;
        }
        let dt = time_s - self.time_s;
        if dt <= 0.0 {
            return Update::Refused;
        }
        if dt > self.config.max_gap_s {
            self.restart(time_s, n, d_w, var_d, var_n);
            return Update::Started;
        }
        let saved = (self.offset, self.tilt);
        let settled = self.settled();
        self.offset
            .predict(dt, self.config.jerk_m_s3, camera_rate_m_s);
        for c in &mut self.tilt {
            c.predict(dt, self.config.angular_jerk_rad_s3, 0.0);
        }
        // The measured normal's tangent angles about the anchor: n ≈
        // anchor + φ × anchor for small φ, φ = anchor × n.
        let phi = self.anchor.cross(&n);
        let z = [phi.dot(&self.basis.0), phi.dot(&self.basis.1)];
        // The fast channels, gated only against a wild sample.
        let (jerk, angular) = (
            self.config.jerk_m_s3 * PACE_JERK_FACTOR,
            self.config.angular_jerk_rad_s3 * PACE_JERK_FACTOR,
        );
        self.fast_offset.predict(dt, jerk, camera_rate_m_s);
        for c in &mut self.fast_tilt {
            c.predict(dt, angular, 0.0);
        }
        let fd = self.fast_offset.innovation(d_w, var_d, 0.0);
        let f1 = self.fast_tilt[0].innovation(z[0], var_n, normal_age_s);
        let f2 = self.fast_tilt[1].innovation(z[1], var_n, normal_age_s);
        self.fast_followed =
            fd.y * fd.y / fd.s + f1.y * f1.y / f1.s + f2.y * f2.y / f2.s <= self.config.gate_chi2;
        if self.fast_followed {
            self.fast_offset.update(fd);
            self.fast_tilt[0].update(f1);
            self.fast_tilt[1].update(f2);
        }
        let d = self.offset.innovation(d_w, var_d, 0.0);
        let t1 = self.tilt[0].innovation(z[0], var_n, normal_age_s);
        let t2 = self.tilt[1].innovation(z[1], var_n, normal_age_s);
        let chi2 = d.y * d.y / d.s + t1.y * t1.y / t1.s + t2.y * t2.y / t2.s;
        let verdict = self.config.judge(
            chi2,
            &mut self.in_a_row,
            &mut self.rejected,
            &mut self.resets,
        );
        match verdict {
            Verdict::Plausible => {}
            Verdict::Reset if settled && self.fast_followed => {
                // The face changed its pace: the fast channels have
                // followed it; go on from them, at the distance measured
                // now (what the twin still lags of it would be caught up
                // by overshooting the rate).
                self.take_fast(time_s);
                self.offset = self.offset.repositioned(d_w, var_d);
                self.fast_offset = self.offset;
                self.time_s = time_s;
                self.reanchor();
                return Update::Reset;
            }
            Verdict::Reset => {
                self.restart(time_s, n, d_w, var_d, var_n);
                return Update::Reset;
            }
            Verdict::Rejected => {
                // Left out: the state goes back to the last update's (the
                // prediction is made again from there next time).
                self.offset = saved.0;
                self.tilt = saved.1;
                return Update::Rejected;
            }
        }
        self.offset.update(d);
        self.tilt[0].update(t1);
        self.tilt[1].update(t2);
        self.time_s = time_s;
        self.updates = self.updates.saturating_add(1);
        // A change of pace the gate does not see at once, in the distance.
        if self
            .offset
            .outpaced(&self.fast_offset, settled, &mut self.pace_run)
        {
            self.take_fast(time_s);
            self.resets += 1;
            self.reanchor();
            return Update::Reset;
        }
        if time_s <= self.follow_until_s && self.fast_followed {
            self.follow_fast();
        }
        self.reanchor();
        Update::Updated
    }

    /// Whether the estimate is reported.
    fn settled(&self) -> bool {
        self.started
            && self.updates >= self.config.settle_updates
            && (self.offset.settled() || self.paced)
    }

    /// The channels take the fast ones' state.
    fn follow_fast(&mut self) {
        self.offset.take(&mut self.fast_offset);
        for (c, f) in self.tilt.iter_mut().zip(&mut self.fast_tilt) {
            c.take(f);
        }
    }

    /// A change of pace at `time_s`: the channels take the fast ones'
    /// state and follow them for [`PACE_FOLLOW_S`].
    fn take_fast(&mut self, time_s: f64) {
        self.follow_fast();
        self.pace_run = 0;
        self.paced = true;
        self.changed_pace = true;
        self.follow_until_s = time_s + PACE_FOLLOW_S;
    }

    /// Whether the last update found the face changing its pace and took
    /// the fast channels' state: the part as a whole started, stopped or
    /// turned back, so its sliding changed pace too ([`Sliding::change_pace`]).
    #[must_use]
    pub const fn changed_pace(&self) -> bool {
        self.changed_pace
    }

    /// Moves the anchor to the estimated normal, the basis turned with it,
    /// so the angles stay small. A rate about a basis vector is the same
    /// number about the turned vector, so the rates carry over as they are.
    fn reanchor(&mut self) {
        let (t1, t2) = self.basis;
        let turn =
            UnitQuaternion::from_scaled_axis(t1 * self.tilt[0].x[0] + t2 * self.tilt[1].x[0]);
        self.anchor = Unit::new_normalize(turn * self.anchor.into_inner());
        // Turned, not chosen afresh: a fixed rule would spin the basis and
        // mix the channels' rates.
        self.basis = (turn * t1, turn * t2);
        for (c, f) in self.tilt.iter_mut().zip(&mut self.fast_tilt) {
            f.x[0] -= c.x[0];
            c.x[0] = 0.0;
        }
    }

    /// The estimate now, once settled; `None` before.
    #[must_use]
    pub fn estimate(&self) -> Option<Estimate> {
        if !self.settled() {
            return None;
        }
        let (t1, t2) = self.basis;
        // The tilts' rates settle later than the distance's (their
        // measurements are noisier): until then the face is taken not to
        // turn.
        let omega = if self.paced || self.tilt.iter().all(Channel::settled) {
            t1 * self.tilt[0].x[1] + t2 * self.tilt[1].x[1]
        } else {
            Vector3::zeros()
        };
        Some(Estimate {
            normal: self.anchor.into_inner(),
            distance_m: self.offset.x[0],
            normal_velocity_m_s: self.offset.x[1],
            normal_velocity_std_m_s: self.offset.p[(1, 1)].sqrt(),
            angular_velocity_rad_s: omega,
            angular_velocity_std_rad_s: [
                self.tilt[0].p[(1, 1)].sqrt(),
                self.tilt[1].p[(1, 1)].sqrt(),
            ],
            sliding_observable: false,
        })
    }

    /// The face predicted `ahead_s` after the last update for a camera
    /// that stands still from then: (normal, distance); `None` before
    /// settling.
    #[must_use]
    pub fn predict(&self, ahead_s: f64) -> Option<(Vector3<f64>, f64)> {
        let e = self.estimate()?;
        let turn = UnitQuaternion::from_scaled_axis(e.angular_velocity_rad_s * ahead_s);
        Some((
            turn * e.normal,
            e.distance_m + e.normal_velocity_m_s * ahead_s,
        ))
    }
}

/// One sheet's sliding track: the face segment's midpoint along the line,
/// relative to the camera's reference point on it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct SlideTrack {
    channel: Channel,
    /// The same channel at [`PACE_JERK_FACTOR`] times the jerk density:
    /// it follows a change of pace within milliseconds, and the channel
    /// takes its state when the two disagree (see [`PACE_CHI2`]).
    fast: Channel,
    /// Samples in a row the two rates disagreed.
    pace_run: u32,
    /// The channel took the fast one's state since it last (re)started:
    /// its rate is in use at the fast one's variance.
    paced: bool,
    /// Until then the channel follows its fast twin (a change of pace was
    /// seen), s.
    follow_until_s: f64,
    /// The interval before the last sample the channel took, s (infinite
    /// after a restart).
    interval_s: f64,
    /// The line's direction in the world the positions are measured along
    /// (kept pointing the same way from sample to sample).
    direction: Vector3<f64>,
    time_s: f64,
    started: bool,
    updates: u32,
    in_a_row: u32,
    /// The chord's length at `chord_time_s` and how fast it changes
    /// (smoothed), m and m/s: see [`CHORD_RATE_LIMIT_M_S`].
    chord_m: f64,
    chord_time_s: f64,
    chord_rate_m_s: f64,
}

impl SlideTrack {
    /// A change of pace at `now_s`: the channel takes its twin's state and
    /// follows it for [`PACE_FOLLOW_S`].
    fn take_fast(&mut self, now_s: f64) {
        self.channel.take(&mut self.fast);
        self.pace_run = 0;
        self.paced = true;
        self.follow_until_s = now_s + PACE_FOLLOW_S;
    }

    /// Whether its rate is in use: measured `settle_updates` times and
    /// about as well as it will be.
    fn settled(&self, settle_updates: u32) -> bool {
        self.updates >= settle_updates && (self.channel.settled() || self.paced)
    }
}

/// A chord whose length changes faster than this is not bounded by the
/// face's edges at both ends (m/s): a rigid face turning about its normal
/// changes it by `L tan α Ω`, a few cm/s at most; a stripe that ends where
/// it is still coming into view (it grows by tenths of a metre a second)
/// does not measure the face's sliding.
pub const CHORD_RATE_LIMIT_M_S: f64 = 0.05;

/// The chord rate's smoothing time, s.
const CHORD_RATE_TIME_S: f64 = 0.01;

/// A step of the chord's length larger than this is one end dropped or
/// misplaced for one sample (the gate's business), not the chord
/// growing, m.
const CHORD_STEP_M: f64 = 0.002;

/// The fast twin's jerk density over the channel's: a change of pace
/// (a part that starts, stops or turns back) shows in it within a few
/// milliseconds, at a few times the rate's noise (docs/moving.md, "A
/// change of pace": 10 before [`PACE_FOLLOW_S`]; with it, 30 was measured
/// best of 10, 20, 30 and 50).
pub const PACE_JERK_FACTOR: f64 = 30.0;

/// After taking the fast twin's state the channel follows the twin for
/// this long, s: the twin has only begun to answer the change when it is
/// taken, and the channel at its own jerk density would answer the rest
/// over its own time constant.
pub const PACE_FOLLOW_S: f64 = 0.05;

/// The channel takes the fast twin's state when their rates differ by
/// more than this in units of the twin's rate variance (χ²(1))
/// [`PACE_RUN`] samples in a row.
pub const PACE_CHI2: f64 = 9.0;

/// See [`PACE_CHI2`].
pub const PACE_RUN: u32 = 3;

/// A line's sample that comes more than this many times its last
/// interval after the last one it took follows missed samples: its fast
/// twin goes on from the channel's prediction (see [`Sliding::update`]).
pub const PACE_GAP_RATIO: f64 = 2.5;

/// The face's sliding along each sheet's line (docs/moving.md, "Sliding"):
/// per sheet, how far the face segment's midpoint lies ahead of a reference
/// point the camera carries (where the lines cross), along the line, and
/// the face's velocity along the line (the offset's rate less the
/// reference point's own, which the robot reports). Measured relative to
/// the camera, no absolute position enters: a line that turns with the
/// camera does not bias the rate. Only a sample whose stripe ends on the face's edges
/// at both ends measures it (an end at the image border says nothing of
/// the face); without such samples the track goes stale and its rate is
/// not reported (unobservable).
#[derive(Debug, Clone, PartialEq)]
pub struct Sliding {
    config: FaceMotionConfig,
    tracks: [SlideTrack; MAX_SHEETS],
    rejected: u64,
    resets: u64,
}

/// One sheet's sliding estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slide {
    /// The line's direction, world frame (unit).
    pub direction: Vector3<f64>,
    /// The segment midpoint's offset ahead of the reference along it, m.
    pub offset_m: f64,
    /// Its rate: the face's velocity along the line, m/s.
    pub rate_m_s: f64,
    /// The rate's standard deviation, m/s.
    pub rate_std_m_s: f64,
}

impl Sliding {
    /// No track yet.
    #[must_use]
    pub fn new(config: FaceMotionConfig) -> Self {
        Self {
            config,
            tracks: [SlideTrack {
                channel: Channel::start(0.0, 1.0, START_RATE_VAR, START_ACCEL_VAR),
                fast: Channel::start(0.0, 1.0, START_RATE_VAR, START_ACCEL_VAR),
                pace_run: 0,
                paced: false,
                follow_until_s: f64::NEG_INFINITY,
                interval_s: f64::INFINITY,
                direction: Vector3::x(),
                time_s: 0.0,
                started: false,
                updates: 0,
                in_a_row: 0,
                chord_m: f64::NAN,
                chord_time_s: 0.0,
                chord_rate_m_s: 0.0,
            }; MAX_SHEETS],
            rejected: 0,
            resets: 0,
        }
    }

    /// Measurements the gate rejected, all sheets.
    #[must_use]
    pub const fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Restarts after implausible jumps, all sheets.
    #[must_use]
    pub const fn resets(&self) -> u64 {
        self.resets
    }

    fn restart(track: &mut SlideTrack, time_s: f64, direction: Vector3<f64>, x: f64, var: f64) {
        track.channel = track
            .channel
            .restarted(x, var, START_RATE_VAR, START_ACCEL_VAR);
        track.fast = track
            .fast
            .restarted(x, var, START_RATE_VAR, START_ACCEL_VAR);
        track.pace_run = 0;
        track.paced = false;
        track.follow_until_s = f64::NEG_INFINITY;
        track.interval_s = f64::INFINITY;
        track.direction = direction;
        track.time_s = time_s;
        track.started = true;
        track.updates = 1;
        track.in_a_row = 0;
    }

    /// Folds in sheet `sheet`'s face segment at `time_s`: its line's
    /// direction, the segment's midpoint less the reference point, and the
    /// reference point's velocity, world frame; the midpoint's deviation
    /// along the line `std_m`.
    pub fn update(
        &mut self,
        sheet: usize,
        time_s: f64,
        direction_w: &Vector3<f64>,
        midpoint_less_reference_w: &Vector3<f64>,
        reference_velocity_w: &Vector3<f64>,
        std_m: f64,
    ) -> Update {
        let finite = time_s.is_finite()
            && std_m.is_finite()
            && std_m > 0.0
            && midpoint_less_reference_w.iter().all(|v| v.is_finite())
            && reference_velocity_w.iter().all(|v| v.is_finite());
        let (Some(track), Some(d)) = (
            self.tracks.get_mut(sheet),
            Unit::try_new(*direction_w, 1e-9).filter(|_| finite),
        ) else {
            return Update::Refused;
        };
        // A chord still growing or shrinking fast does not end on edges.
        let chord = direction_w.norm();
        let dt_chord = time_s - track.chord_time_s;
        if track.chord_m.is_finite() && dt_chord > 0.0 && dt_chord <= self.config.max_gap_s {
            let step = chord - track.chord_m;
            if step.abs() <= CHORD_STEP_M {
                let k = 1.0 - (-dt_chord / CHORD_RATE_TIME_S).exp();
                track.chord_rate_m_s += k * (step / dt_chord - track.chord_rate_m_s);
            }
        } else {
            track.chord_rate_m_s = 0.0;
        }
        track.chord_m = chord;
        track.chord_time_s = time_s;
        if track.chord_rate_m_s.abs() > CHORD_RATE_LIMIT_M_S {
            return Update::Unbounded;
        }
        // The segment's ends come in profile order: keep the direction
        // pointing the way it did.
        let mut d = d.into_inner();
        if track.started && d.dot(&track.direction) < 0.0 {
            d = -d;
        }
        let x = d.dot(midpoint_less_reference_w);
        let input = d.dot(reference_velocity_w);
        let var = std_m * std_m;
        let dt = time_s - track.time_s;
        if !track.started || dt > self.config.max_gap_s {
            Self::restart(track, time_s, d, x, var);
            return Update::Started;
        }
        if dt <= 0.0 {
            return Update::Refused;
        }
        let saved = track.channel;
        let was_settled = track.settled(self.config.settle_updates);
        track.channel.predict(dt, self.config.jerk_m_s3, input);
        if dt > PACE_GAP_RATIO * track.interval_s {
            // Samples were missed: over the gap the twin's prediction has
            // spread at its high jerk density, so far that the next sample
            // would move its rate by about a tenth of a metre a second (a
            // chord centre found again a millimetre along reads as
            // sliding). It goes on from the channel's prediction instead.
            track.fast = track.channel;
        } else {
            track
                .fast
                .predict(dt, self.config.jerk_m_s3 * PACE_JERK_FACTOR, input);
        }
        let fast = track.fast.innovation(x, var, 0.0);
        if fast.y * fast.y / fast.s <= self.config.gate_chi2 {
            track.fast.update(fast);
        }
        let innovation = track.channel.innovation(x, var, 0.0);
        let verdict = self.config.judge(
            innovation.y * innovation.y / innovation.s,
            &mut track.in_a_row,
            &mut self.rejected,
            &mut self.resets,
        );
        match verdict {
            Verdict::Plausible => {}
            Verdict::Reset if was_settled => {
                // The chord's centre jumped (an end misplaced for a while,
                // or found again), or the face changed its pace: start the
                // position again from here and keep the rate, which the
                // next samples correct if the pace did change (a restart
                // would leave the line without a rate until it settles).
                track.channel = track.channel.repositioned(x, var);
                track.fast = track.fast.repositioned(x, var);
                track.direction = d;
                track.time_s = time_s;
                track.interval_s = dt;
                track.in_a_row = 0;
                return Update::Reset;
            }
            Verdict::Reset => {
                Self::restart(track, time_s, d, x, var);
                return Update::Reset;
            }
            Verdict::Rejected => {
                track.channel = saved;
                return Update::Rejected;
            }
        }
        track.channel.update(innovation);
        // A change of pace: the channel takes the fast twin's state.
        let outpaced = track
            .channel
            .outpaced(&track.fast, was_settled, &mut track.pace_run);
        track.direction = d;
        track.time_s = time_s;
        track.updates = track.updates.saturating_add(1);
        track.interval_s = dt;
        if outpaced {
            track.take_fast(time_s);
            self.resets += 1;
            return Update::Reset;
        }
        if time_s <= track.follow_until_s {
            track.channel.take(&mut track.fast);
        }
        Update::Updated
    }

    /// The part changed its pace (the plane filter saw it first:
    /// [`FaceMotion::changed_pace`]): every settled line takes its fast
    /// twin's state now rather than wait for its own samples to show it
    /// (counted in the resets).
    pub fn change_pace(&mut self, now_s: f64) {
        let (settle, gap) = (self.config.settle_updates, self.config.max_gap_s);
        for track in &mut self.tracks {
            if track.started && now_s - track.time_s <= gap && track.settled(settle) {
                track.take_fast(now_s);
                self.resets += 1;
            }
        }
    }

    /// Sheet `sheet`'s line direction (world frame) and its chord centre's
    /// offset ahead of the reference, m, from its first measurement on
    /// (before the rate settles); `None` once the last measurement is older
    /// than `max_gap_s`.
    #[must_use]
    pub fn position(&self, sheet: usize, now_s: f64) -> Option<(Vector3<f64>, f64)> {
        let t = self.tracks.get(sheet)?;
        (t.started && now_s - t.time_s <= self.config.max_gap_s)
            .then_some((t.direction, t.channel.x[0]))
    }

    /// Sheet `sheet`'s estimate at `now_s`: `None` before it settles, or
    /// once its last measurement is older than `max_gap_s` (no edge in
    /// view: unobservable).
    #[must_use]
    pub fn estimate(&self, sheet: usize, now_s: f64) -> Option<Slide> {
        let t = self.tracks.get(sheet)?;
        let fresh = t.started
            && t.settled(self.config.settle_updates)
            && now_s - t.time_s <= self.config.max_gap_s;
        fresh.then(|| Slide {
            direction: t.direction,
            offset_m: t.channel.x[0],
            rate_m_s: t.channel.x[1],
            rate_std_m_s: t.channel.p[(1, 1)].sqrt(),
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// SplitMix64 and Box–Muller.
    pub(crate) struct Noise(pub(crate) u64);
    impl Noise {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        pub(crate) fn gauss(&mut self) -> f64 {
            let (a, b) = (self.next().max(1e-300), self.next());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
        /// `n` as measured: tilted about each of its tangent axes by a
        /// normal error of deviation `std` (radians).
        fn tilted(&mut self, n: Vector3<f64>, std: f64) -> Vector3<f64> {
            let (t1, t2) = tangent_basis(&Unit::new_normalize(n));
            let e = t1 * (std * self.gauss()) + t2 * (std * self.gauss());
            UnitQuaternion::from_scaled_axis(e) * n
        }
    }

    /// A measurement at `t` of a normal seen now.
    fn at(t: f64, n: Vector3<f64>, d: f64, camera_rate: f64) -> FaceSample {
        FaceSample {
            time_s: t,
            normal_w: n,
            normal_age_s: 0.0,
            distance_m: d,
            camera_rate_m_s: camera_rate,
        }
    }

    const STD_D: f64 = 0.0005;
    const STD_N: f64 = 0.002;

    /// A face whose plane at time t is `n(t)ᵀX = d0 + v t`, n turning at
    /// `w` about an axis perpendicular to it, measured at 1 kHz for
    /// `seconds` with the noise above.
    fn fly(v: f64, w: Vector3<f64>, seconds: f64, seed: u64) -> FaceMotion {
        let mut f = FaceMotion::new(FaceMotionConfig::default());
        let mut noise = Noise(seed);
        let n0 = Vector3::new(0.2, -0.1, 1.0).normalize();
        for k in 0..(seconds * 1000.0) as usize {
            let t = k as f64 * 1e-3;
            let n = UnitQuaternion::from_scaled_axis(w * t) * n0;
            let d = 0.6 + v * t + STD_D * noise.gauss();
            let measured = noise.tilted(n, STD_N);
            let u = f.update(&at(t, measured, d, 0.0), STD_D, STD_N);
            assert!(
                matches!(u, Update::Started | Update::Updated),
                "step {k}: {u:?}"
            );
        }
        f
    }

    #[test]
    fn a_face_at_rest_has_no_velocity_within_its_bound() {
        let e = fly(0.0, Vector3::zeros(), 2.0, 1).estimate().unwrap();
        assert!(
            e.normal_velocity_m_s.abs() < 3.0 * e.normal_velocity_std_m_s,
            "{e:?}"
        );
        assert!(e.normal_velocity_std_m_s < 0.01, "{e:?}");
        assert!(!e.sliding_observable);
    }

    #[test]
    fn a_face_approaching_at_a_tenth_of_a_metre_per_second_is_measured() {
        let f = fly(-0.1, Vector3::zeros(), 2.0, 2);
        let e = f.estimate().unwrap();
        let err = e.normal_velocity_m_s + 0.1;
        assert!(err.abs() < 3.0 * e.normal_velocity_std_m_s, "{e:?}");
        assert!(err.abs() < 0.01, "{e:?}");
        // The plane predicted 0.1 s ahead: 1 cm nearer.
        let (_, d) = f.predict(0.1).unwrap();
        assert!((d - (0.6 - 0.1 * 2.099)).abs() < 0.002, "{d}");
        assert_eq!(f.resets(), 0);
    }

    #[test]
    fn a_turning_face_gives_its_angular_velocity() {
        let n0 = Vector3::new(0.2, -0.1, 1.0).normalize();
        let axis = n0.cross(&Vector3::x()).normalize();
        let w = axis * 0.2;
        let e = fly(0.0, w, 3.0, 3).estimate().unwrap();
        let err = e.angular_velocity_rad_s - w;
        let bound = 3.0 * e.angular_velocity_std_rad_s[0].max(e.angular_velocity_std_rad_s[1]);
        assert!(err.norm() < bound.max(0.005), "{e:?} against {w:?}");
        assert!(e.angular_velocity_rad_s.dot(&e.normal).abs() < 1e-9);
    }

    #[test]
    fn a_face_turning_faster_is_estimated_now_from_a_normal_seen_late() {
        // The face turns ever faster (0.1 rad/s², constant acceleration);
        // the normal arrives as it was 20 ms before, as the normal
        // estimator gives it. Modelled, the lag leaves no error in the
        // rate (unmodelled it would be 0.1 × 0.02 = 2 mrad/s) nor in the
        // normal (2 s in: 4 mrad).
        let n0 = Vector3::new(0.2, -0.1, 1.0).normalize();
        let axis = n0.cross(&Vector3::x()).normalize();
        let (alpha, lag, std_n) = (0.1, 0.02, 1e-5);
        let normal_at =
            |t: f64| UnitQuaternion::from_scaled_axis(axis * (0.5 * alpha * t * t)) * n0;
        // A smooth face: a low jerk density, so the noise averages out.
        let mut f = FaceMotion::new(FaceMotionConfig {
            angular_jerk_rad_s3: 0.01,
            ..FaceMotionConfig::default()
        });
        let mut noise = Noise(11);
        let end = 2.0;
        for k in 0..=2000u32 {
            let t = f64::from(k) * 1e-3;
            let seen = (t - lag).max(0.0);
            let measured = noise.tilted(normal_at(seen), std_n);
            let sample = FaceSample {
                normal_age_s: if t >= lag { lag } else { t },
                ..at(t, measured, 0.6, 0.0)
            };
            let u = f.update(&sample, STD_D, std_n);
            assert!(
                matches!(u, Update::Started | Update::Updated),
                "step {k}: {u:?}"
            );
        }
        let e = f.estimate().unwrap();
        let rate_err = (e.angular_velocity_rad_s - axis * (alpha * end)).norm();
        assert!(rate_err < 2e-4, "rate off by {rate_err} rad/s: {e:?}");
        let normal_err = e.normal.angle(&normal_at(end));
        assert!(normal_err < 1e-4, "normal off by {normal_err} rad");
    }

    #[test]
    fn a_restarted_filter_reports_each_rate_once_it_is_measured_about_as_well_as_it_will_be() {
        // A face coming at 0.1 m/s and turning at 0.1 rad/s, 1 s of
        // samples, then a jump of 5 cm: after the reset the distance's rate
        // is reported first, the turning later, each within twice the
        // deviation it has 1 s on (to 1 %: the samples the gate left out
        // widen the reference's next step a little past its steady value).
        let n0 = Vector3::new(0.2, -0.1, 1.0).normalize();
        let w = n0.cross(&Vector3::x()).normalize() * 0.1;
        let mut f = FaceMotion::new(FaceMotionConfig::default());
        let mut noise = Noise(12);
        let (mut back, mut turning) = (None, None);
        for k in 0..3000u32 {
            let t = f64::from(k) * 1e-3;
            let jump = if k >= 1000 { 0.05 } else { 0.0 };
            let n = UnitQuaternion::from_scaled_axis(w * t) * n0;
            let measured = noise.tilted(n, STD_N);
            let d = 0.6 - 0.1 * t + jump + STD_D * noise.gauss();
            f.update(&at(t, measured, d, 0.0), STD_D, STD_N);
            let Some(e) = f.estimate().filter(|_| k > 1003) else {
                continue;
            };
            back.get_or_insert((k, e.normal_velocity_std_m_s));
            if e.angular_velocity_rad_s != Vector3::zeros() {
                turning.get_or_insert((k, e.angular_velocity_std_rad_s[0]));
            }
        }
        assert_eq!(f.resets(), 1);
        let (back, std_v) = back.expect("reported again");
        let (turning, std_w) = turning.expect("turning reported again");
        let end = f.estimate().unwrap();
        assert!(back >= 1003 + 20 && back < turning, "{back} then {turning}");
        assert!(
            std_v <= 2.02 * end.normal_velocity_std_m_s,
            "{std_v} against {end:?}"
        );
        assert!(
            std_w <= 2.02 * end.angular_velocity_std_rad_s[0],
            "{std_w} against {end:?}"
        );
        assert!((end.normal_velocity_m_s + 0.1).abs() < 0.01, "{end:?}");
    }

    /// A face at rest for 1 s that then comes at `v` along its normal,
    /// 1 kHz: per millisecond after the start, the reported normal
    /// velocity (`None`: not reported).
    fn start_at(v: f64, seed: u64) -> (FaceMotion, Vec<Option<f64>>) {
        // The servo's distance deviation (servo.motion.distance_std_m).
        const STD: f64 = 0.00005;
        let mut f = FaceMotion::new(FaceMotionConfig::default());
        let mut noise = Noise(seed);
        let n = Vector3::new(0.2, -0.1, 1.0).normalize();
        let mut after = Vec::new();
        for k in 0..1100u32 {
            let t = f64::from(k) * 1e-3;
            let d = 0.6 + v * (t - 1.0).max(0.0) + STD * noise.gauss();
            f.update(&at(t, noise.tilted(n, STD_N), d, 0.0), STD, STD_N);
            if k >= 1000 {
                after.push(f.estimate().map(|e| e.normal_velocity_m_s));
            }
        }
        (f, after)
    }

    #[test]
    fn a_face_that_starts_moving_is_followed_within_milliseconds() {
        // A part that starts at full speed, unannounced: the gate sees the
        // distance run away within a few samples, and the filter goes on
        // from its fast channels, which have followed it, rather than
        // start again and wait 30 ms to settle. What the feed-forward
        // loses is the rate's error summed: the camera's lag behind the
        // face.
        for (v, seed) in [(-0.15, 1), (0.05, 2), (0.2, 3)] {
            let (f, after) = start_at(v, seed);
            let mut lag = 0.0f64;
            let mut peak = 0.0f64;
            for r in &after {
                let r = r.expect("the estimate is reported throughout");
                lag += (v - r) * 1e-3;
                peak = peak.max(lag.abs());
            }
            // As if unfed for 8 ms at most, then caught up.
            assert!(peak < 0.008 * v.abs(), "v {v}: lag peaks at {peak} m");
            assert!(
                lag.abs() < 0.004 * v.abs(),
                "v {v}: lag {lag} m after 0.1 s"
            );
            assert!(f.resets() <= 3, "v {v}: {} resets", f.resets());
        }
    }

    #[test]
    fn a_line_that_starts_sliding_is_followed_within_milliseconds() {
        // At the sliding's measured noise (0.3 mm), a face that starts
        // sliding at 0.1 m/s along the line after 1 s at rest.
        let mut f = Sliding::new(FaceMotionConfig::default());
        let mut noise = Noise(5);
        let d = Vector3::new(1.0, 0.2, 0.0).normalize();
        let still = Vector3::zeros();
        let mut within = None;
        for k in 0..1200u32 {
            let t = f64::from(k) * 1e-3;
            let x = 0.01 + 0.1 * (t - 1.0).max(0.0) + 0.0003 * noise.gauss();
            f.update(0, t, &(d * 0.1), &(d * x), &still, 0.0003);
            if k >= 1000 {
                let e = f.estimate(0, t).expect("reported throughout");
                if within.is_none() && (e.rate_m_s - 0.1).abs() < 0.02 {
                    within = Some(k - 1000);
                }
            }
        }
        let within = within.expect("followed");
        assert!(within <= 20, "within 2 cm/s after {within} ms");
        let e = f.estimate(0, 1.199).unwrap();
        assert!((e.rate_m_s - 0.1).abs() < 3.0 * e.rate_std_m_s, "{e:?}");
    }

    /// A line that starts sliding at `v` after 1 s at rest, at the sliding's
    /// noise; the plane filter's change of pace passed on `told_ms` after
    /// the start (never: `None`). The camera's lag behind the line (the
    /// rate's error summed) over the next 0.1 s: its peak, and where it
    /// ends.
    fn slide_lag(v: f64, seed: u64, told_ms: Option<u32>) -> (f64, f64) {
        let mut f = Sliding::new(FaceMotionConfig::default());
        let mut noise = Noise(seed);
        let d = Vector3::new(1.0, 0.2, 0.0).normalize();
        let still = Vector3::zeros();
        let (mut lag, mut peak) = (0.0f64, 0.0f64);
        for k in 0..1100u32 {
            let t = f64::from(k) * 1e-3;
            if told_ms.is_some_and(|ms| k == 1000 + ms) {
                f.change_pace(t);
            }
            let x = 0.01 + v * (t - 1.0).max(0.0) + 0.0003 * noise.gauss();
            f.update(0, t, &(d * 0.1), &(d * x), &still, 0.0003);
            if k >= 1000 {
                let e = f.estimate(0, t).expect("reported throughout");
                lag += (v - e.rate_m_s) * 1e-3;
                peak = peak.max(lag.abs());
            }
        }
        (peak, lag)
    }

    #[test]
    fn a_change_of_pace_the_plane_sees_takes_the_lines_along() {
        // A rigid part starts as a whole: the plane filter sees it first
        // (its distance is 6 times less noisy than a chord's centre) and
        // passes it on. Each line then follows its fast twin for
        // PACE_FOLLOW_S rather than wait for its own samples to show it.
        for (v, seed) in [(0.15, 7), (-0.1, 8), (0.05, 9)] {
            let (told, told_end) = slide_lag(v, seed, Some(6));
            let (alone, _) = slide_lag(v, seed, None);
            eprintln!(
                "v {v}: lag peaks at {:.3} mm told at 6 ms ({:.3} mm after 0.1 s), {:.3} mm alone",
                told * 1e3,
                told_end * 1e3,
                alone * 1e3
            );
            assert!(told < 0.85 * alone, "v {v}: {told} m against {alone} m");
            assert!(told < 0.01 * v.abs(), "v {v}: lag peaks at {told} m");
            assert!(told_end.abs() < 0.004 * v.abs(), "v {v}: {told_end} m");
        }
        // A line already settled at rest that is told of a change it does
        // not share (the part moved only along its normal) stays at rest.
        // It follows its twin's noise for PACE_FOLLOW_S: the camera would
        // wander by less than 0.5 mm (0.06-0.2 mm untold, measured).
        for seed in 10..14 {
            let (peak, lag) = slide_lag(0.0, seed, Some(6));
            let (alone, _) = slide_lag(0.0, seed, None);
            eprintln!(
                "at rest: {:.3} mm told, {:.3} mm alone",
                peak * 1e3,
                alone * 1e3
            );
            assert!(peak < 5e-4 && lag.abs() < 5e-4, "{peak} {lag}");
        }
    }

    #[test]
    fn a_chord_centre_that_moved_while_out_of_view_is_not_taken_for_a_change_of_pace() {
        // A line at rest whose ends leave the face's edges for 9 ms and
        // come back with its centre 1 mm along (an end found again on
        // another point of the edge): the twin, whose prediction has
        // spread over the gap at its high jerk density, would read the
        // step as sliding and the channel take it (0.12, 0.06 and 0.09 m/s
        // at most for these three, measured; 0.04, 0.06 and 0.07 with the
        // twin going on from the channel).
        for (jump, seed) in [(0.001, 11), (-0.0015, 12), (0.002, 13)] {
            let mut f = Sliding::new(FaceMotionConfig::default());
            let mut noise = Noise(seed);
            let d = Vector3::new(1.0, 0.2, 0.0).normalize();
            let still = Vector3::zeros();
            let mut worst = 0.0f64;
            for k in 0..1300u32 {
                if (1000..1009).contains(&k) {
                    continue;
                }
                let t = f64::from(k) * 1e-3;
                let x = 0.01 + if k >= 1009 { jump } else { 0.0 } + 0.0003 * noise.gauss();
                f.update(0, t, &(d * 0.1), &(d * x), &still, 0.0003);
                if k >= 1009
                    && let Some(e) = f.estimate(0, t)
                {
                    worst = worst.max(e.rate_m_s.abs());
                }
            }
            eprintln!(
                "jump {:.1} mm: the rate reaches {:.3} m/s",
                jump * 1e3,
                worst
            );
            assert!(worst < 0.08, "jump {jump}: {worst} m/s");
        }
    }

    #[test]
    fn an_outlier_is_rejected_a_jump_resets_and_bad_input_is_refused() {
        let mut f = fly(0.0, Vector3::zeros(), 1.0, 4);
        let n = Vector3::new(0.2, -0.1, 1.0);
        // One implausible sample: left out, the track goes on.
        assert_eq!(
            f.update(&at(1.0, n, 0.65, 0.0), STD_D, STD_N),
            Update::Rejected
        );
        assert_eq!(
            f.update(&at(1.001, n, 0.6, 0.0), STD_D, STD_N),
            Update::Updated
        );
        assert!(f.estimate().is_some());
        // The face 5 cm away for good: rejected twice, then a reset.
        assert_eq!(
            f.update(&at(1.002, n, 0.65, 0.0), STD_D, STD_N),
            Update::Rejected
        );
        assert_eq!(
            f.update(&at(1.003, n, 0.65, 0.0), STD_D, STD_N),
            Update::Rejected
        );
        assert_eq!(
            f.update(&at(1.004, n, 0.65, 0.0), STD_D, STD_N),
            Update::Reset
        );
        assert_eq!((f.resets(), f.rejected()), (1, 4));
        assert!(
            f.estimate().is_none(),
            "a restarted filter has no rates yet"
        );
        assert_eq!(
            f.update(&at(1.005, Vector3::zeros(), 0.65, 0.0), STD_D, STD_N),
            Update::Refused
        );
        assert_eq!(
            f.update(&at(1.005, n, f64::NAN, 0.0), STD_D, STD_N),
            Update::Refused
        );
        assert_eq!(
            f.update(&at(0.5, n, 0.65, 0.0), STD_D, STD_N),
            Update::Refused,
            "time going back"
        );
        assert_eq!(
            f.update(&at(1.005, n, 0.65, 0.0), STD_D, STD_N),
            Update::Updated
        );
    }

    #[test]
    fn a_face_sliding_along_the_line_is_measured_and_goes_stale_without_edges() {
        let mut f = Sliding::new(FaceMotionConfig::default());
        let mut noise = Noise(9);
        let d = Vector3::new(1.0, 0.2, 0.0).normalize();
        let still = Vector3::zeros();
        for k in 0..2000u32 {
            let t = f64::from(k) * 1e-3;
            // The camera follows at 0.06 m/s along the line; the midpoint
            // slides at 0.1 m/s, so it draws ahead at 0.04 m/s. The
            // segment's ends come in either order.
            let ahead = d * (0.01 + 0.04 * t + 0.001 * noise.gauss());
            let dir = if k % 2 == 0 { d } else { -d };
            let u = f.update(1, t, &dir, &ahead, &(d * 0.06), 0.001);
            assert!(matches!(u, Update::Started | Update::Updated), "{k}: {u:?}");
        }
        let e = f.estimate(1, 1.999).unwrap();
        assert!((e.rate_m_s - 0.1).abs() < 3.0 * e.rate_std_m_s, "{e:?}");
        // One sample's rate, not an average: its deviation is about 1 cm/s
        // here (the law smooths it over 1/λ_t).
        assert!(e.rate_std_m_s < 0.012, "{e:?}");
        assert!((e.offset_m - 0.09).abs() < 0.002, "{e:?}");
        assert!(f.estimate(0, 1.999).is_none(), "sheet 0 was never measured");
        // No edge in view for longer than max_gap_s: unobservable.
        assert!(f.estimate(1, 2.2).is_none());
        // A 5 cm jump that stays: rejected twice, then a reset.
        let far = d * 0.14;
        assert_eq!(f.update(1, 2.0, &d, &far, &still, 0.001), Update::Rejected);
        assert_eq!(
            f.update(1, 2.001, &d, &far, &still, 0.001),
            Update::Rejected
        );
        assert_eq!(f.update(1, 2.002, &d, &far, &still, 0.001), Update::Reset);
        assert_eq!((f.resets(), f.rejected()), (1, 3));
        // The line had settled: its position starts again from the jump,
        // its rate is kept (the next samples correct it if the pace
        // changed), so the line is not left without a rate.
        let after = f
            .estimate(1, 2.002)
            .expect("a settled line keeps its rate over a reset");
        assert!((after.offset_m - 0.14).abs() < 1e-9, "{after:?}");
        assert!(
            (after.rate_m_s - e.rate_m_s).abs() < 0.01,
            "{after:?} against {e:?}"
        );
        assert_eq!(
            f.update(1, 2.003, &Vector3::zeros(), &far, &still, 0.001),
            Update::Refused
        );
        assert_eq!(f.update(7, 2.003, &d, &far, &still, 0.001), Update::Refused);
    }

    #[test]
    fn a_stripe_still_coming_into_view_does_not_measure_sliding() {
        // One end of the segment runs out at 0.4 m/s for 0.15 s (the stripe
        // is still coming into view: that end is not the face's edge), so
        // the midpoint runs at 0.2 m/s over a face at rest; then it stays.
        let mut f = Sliding::new(FaceMotionConfig::default());
        let mut noise = Noise(4);
        let d = Vector3::new(0.3, 1.0, 0.0).normalize();
        let still = Vector3::zeros();
        let mut unbounded = 0;
        for k in 0..400u32 {
            let t = f64::from(k) * 1e-3;
            let grown = 0.4 * t.min(0.15);
            let chord = d * (0.06 + grown);
            let ahead = d * (0.5 * grown + 0.0002 * noise.gauss());
            match f.update(0, t, &chord, &ahead, &still, 0.002) {
                Update::Unbounded => unbounded += 1,
                u => assert!(matches!(u, Update::Started | Update::Updated), "{k}: {u:?}"),
            }
            if (0.02..0.15).contains(&t) {
                assert!(f.estimate(0, t).is_none(), "{t}: {:?}", f.estimate(0, t));
            }
        }
        assert!(unbounded > 120, "{unbounded}");
        assert_eq!(f.rejected(), 0);
        let e = f.estimate(0, 0.399).unwrap();
        assert!(e.rate_m_s.abs() < 0.01, "{e:?}");
    }

    #[test]
    fn the_cameras_own_motion_is_taken_out_of_the_faces() {
        // The face comes at 0.1 m/s and the camera backs away at the same
        // speed: the distance stays, the face's velocity is still -0.1.
        let mut f = FaceMotion::new(FaceMotionConfig::default());
        let mut noise = Noise(5);
        let n = Vector3::new(0.2, -0.1, 1.0);
        for k in 0..2000u32 {
            let t = f64::from(k) * 1e-3;
            let d = 0.3 + STD_D * noise.gauss();
            f.update(&at(t, n, d, -0.1), STD_D, STD_N);
        }
        let e = f.estimate().unwrap();
        let err = e.normal_velocity_m_s + 0.1;
        assert!(err.abs() < 3.0 * e.normal_velocity_std_m_s, "{e:?}");
        assert!(err.abs() < 0.01, "{e:?}");
    }
}
