//! Face normal estimation from stripe directions with quaternions (method.md §3).
//!
//! Each measured stripe direction l_k (camera frame) is rotated into the
//! world, w_k = q_k (0, l_k) q̄_k, with the orientation the robot reported for
//! that sample. The face normal n_W is orthogonal to every w_k, so it is the
//! eigenvector of the smallest eigenvalue of M = Σ c_k w_k w_kᵀ. Older
//! directions fade with a time constant, so the estimate follows the newest
//! data; when all retained directions are nearly parallel (λ₂/λ₃ below the
//! threshold) the normal is not observable and the last good estimate (or
//! the prior) is kept.

use nalgebra::{Matrix3, SymmetricEigen, UnitQuaternion, Vector3};
use reach_config::{ConfigError, in_range_open_low};

/// Tuning of the normal estimator.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormalConfig {
    /// Directions fade as exp(−Δt / forget_time_s).
    pub forget_time_s: f64,
    /// λ₂/λ₃ at or above which the normal counts as observed.
    pub observability_threshold: f64,
}

impl NormalConfig {
    /// Checks every key under `key` (e.g. `servo.normalconfig`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        in_range_open_low(
            &format!("{key}.forget_time_s"),
            self.forget_time_s,
            0.0,
            1e6,
        )?;
        in_range_open_low(
            &format!("{key}.observability_threshold"),
            self.observability_threshold,
            0.0,
            1.0,
        )?;
        Ok(())
    }
}

impl Default for NormalConfig {
    fn default() -> Self {
        Self {
            forget_time_s: 5.0,
            observability_threshold: 1e-3,
        }
    }
}

/// The estimator's answer after an update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEstimate {
    /// Unit face normal in the world frame, pointing away from the camera.
    pub normal_in_world: Vector3<f64>,
    /// λ₂/λ₃ of the weighted scatter.
    pub observability: f64,
    /// Whether `normal_in_world` comes from the current data (true) or is the
    /// last good estimate / prior held over (false).
    pub observed: bool,
    /// The mean age of the directions in the scatter, by their weights,
    /// seconds: a face that turns at Ω is seen where it was this long ago
    /// (docs/moving.md, "The normal's lag").
    pub mean_age_s: f64,
}

/// Face normal estimator.
#[derive(Debug, Clone)]
pub struct NormalEstimator {
    config: NormalConfig,
    scatter: Matrix3<f64>,
    /// The total weight of the directions in the scatter, and the sum of
    /// their weights times their ages (seconds).
    weight: f64,
    weighted_age_s: f64,
    last_time_s: Option<f64>,
    held: Option<Vector3<f64>>,
    ever_observed: bool,
}

impl NormalEstimator {
    /// An empty estimator; `prior` is used until the data make the normal observable.
    #[must_use]
    pub fn new(config: NormalConfig, prior: Option<Vector3<f64>>) -> Self {
        Self {
            config,
            scatter: Matrix3::zeros(),
            weight: 0.0,
            weighted_age_s: 0.0,
            last_time_s: None,
            held: prior.map(|p| p.normalize()),
            ever_observed: false,
        }
    }

    /// Starts over from `normal` (world frame): the scatter of directions
    /// seen so far is dropped. Self-calibration calls it once σ̂ is known,
    /// since the directions were reconstructed through the nominal σ.
    pub fn restart_from(&mut self, normal: &Vector3<f64>) {
        self.scatter = Matrix3::zeros();
        self.weight = 0.0;
        self.weighted_age_s = 0.0;
        self.held = Some(normal.normalize());
    }

    /// Whether the normal has been observed at least once since construction.
    #[must_use]
    pub const fn ever_observed(&self) -> bool {
        self.ever_observed
    }

    /// Adds one sample's stripe directions (camera frame, any length) seen at
    /// orientation `camera_in_world` and time `time_s`; `towards_face` is a
    /// camera-frame vector from the camera to the stripe (for the sign).
    /// Returns `None` until some normal (observed or prior) is available.
    pub fn update(
        &mut self,
        time_s: f64,
        camera_in_world: &UnitQuaternion<f64>,
        directions_in_camera: &[Vector3<f64>],
        towards_face_in_camera: &Vector3<f64>,
    ) -> Option<NormalEstimate> {
        if let Some(last) = self.last_time_s {
            let dt = (time_s - last).max(0.0);
            let fade = (-dt / self.config.forget_time_s).exp();
            self.scatter *= fade;
            self.weighted_age_s = (self.weighted_age_s + self.weight * dt) * fade;
            self.weight *= fade;
        }
        self.last_time_s = Some(time_s);
        for d in directions_in_camera {
            let norm = d.norm();
            if norm > 1e-12 && norm.is_finite() {
                let w = camera_in_world * (d / norm);
                self.scatter += w * w.transpose();
                self.weight += 1.0;
            }
        }
        let eig = SymmetricEigen::new(self.scatter);
        let mut order = [0usize, 1, 2];
        order.sort_unstable_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (l2, l3) = (eig.eigenvalues[order[1]], eig.eigenvalues[order[2]]);
        let observability = if l3 > 1e-300 { (l2 / l3).max(0.0) } else { 0.0 };
        let towards_world = camera_in_world * towards_face_in_camera;
        let observed = observability >= self.config.observability_threshold;
        if observed {
            let mut n: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
            if n.dot(&towards_world) < 0.0 {
                n = -n;
            }
            self.held = Some(n);
            self.ever_observed = true;
        }
        let mean_age_s = if self.weight > 0.0 {
            self.weighted_age_s / self.weight
        } else {
            0.0
        };
        self.held.map(|normal_in_world| NormalEstimate {
            normal_in_world,
            observability,
            observed,
            mean_age_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sheet::LightSheet;

    /// Stripe direction in the camera for a face n_W·X = d seen from pose (q, c).
    fn stripe_dir(
        sheet: &LightSheet,
        q: &UnitQuaternion<f64>,
        c: &Vector3<f64>,
        n_w: &Vector3<f64>,
        d: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let n_c = q.inverse() * n_w;
        let r = d - n_w.dot(c);
        let line = sheet.stripe_line(&n_c, r).unwrap();
        let dir = sheet.stripe_direction(&line);
        // A point of the stripe: on the optical-axis-nearest part, any point works for the sign.
        let p = n_c * r;
        (dir, p)
    }

    #[test]
    fn one_sheet_at_two_orientations_ten_degrees_apart_recovers_the_face() {
        let sheet = LightSheet::crossing_axis(0.05, 0.3, false);
        let n_w = Vector3::new(0.1, 0.25, 1.0).normalize();
        let c = Vector3::new(0.01, -0.02, 0.0);
        let q0 = UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.03, 0.02));
        let q1 = q0 * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 10f64.to_radians()));
        let mut est = NormalEstimator::new(NormalConfig::default(), None);
        let (d0, p0) = stripe_dir(&sheet, &q0, &c, &n_w, 0.4);
        assert!(
            est.update(0.0, &q0, &[d0], &p0).is_none(),
            "one direction cannot fix a normal"
        );
        let (d1, p1) = stripe_dir(&sheet, &q1, &c, &n_w, 0.4);
        let e = est.update(0.001, &q1, &[d1], &p1).unwrap();
        assert!(e.observed);
        let err = e.normal_in_world.angle(&n_w).to_degrees();
        assert!(err < 0.5, "error {err}°");
    }

    #[test]
    fn two_sheets_in_one_sample_recover_the_face() {
        let sheets = [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
        ];
        let n_w = Vector3::new(-0.3, 0.1, 1.0).normalize();
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, 0.1, -0.4));
        let c = Vector3::zeros();
        let (a, p) = stripe_dir(&sheets[0], &q, &c, &n_w, 0.35);
        let (b, _) = stripe_dir(&sheets[1], &q, &c, &n_w, 0.35);
        let mut est = NormalEstimator::new(NormalConfig::default(), None);
        let e = est.update(0.0, &q, &[a, b], &p).unwrap();
        assert!(e.observed && e.observability > 0.1);
        assert!(e.normal_in_world.angle(&n_w).to_degrees() < 0.5);
    }

    #[test]
    fn the_prior_is_held_until_observed_and_the_last_good_after() {
        let prior = Vector3::new(0.0, 0.0, 1.0);
        let mut est = NormalEstimator::new(
            NormalConfig {
                forget_time_s: 0.01,
                ..NormalConfig::default()
            },
            Some(prior),
        );
        let q = UnitQuaternion::identity();
        let e = est.update(0.0, &q, &[Vector3::x()], &Vector3::z()).unwrap();
        assert!(!e.observed && e.normal_in_world == prior);
        let e = est
            .update(0.001, &q, &[Vector3::new(0.0, 1.0, 0.3)], &Vector3::z())
            .unwrap();
        assert!(e.observed);
        let good = e.normal_in_world;
        // Much later, only one direction remains in memory: hold the last good one.
        let e = est
            .update(10.0, &q, &[Vector3::x()], &Vector3::z())
            .unwrap();
        assert!(!e.observed && e.normal_in_world == good);
    }

    #[test]
    fn a_turning_face_is_seen_where_it_was_the_mean_age_ago() {
        // Two sheets at 1 kHz on a face turning at 0.2 rad/s, 20 ms memory:
        // the estimate lags by the scatter's mean age, which is then
        // dt e^(-dt/T) / (1 - e^(-dt/T)) (the weights of a geometric series).
        let sheets = [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
        ];
        let (dt, forget) = (0.001, 0.02);
        let omega = Vector3::new(0.0, 0.2, 0.0);
        let n0 = Vector3::new(0.1, -0.05, 1.0).normalize();
        let q = UnitQuaternion::identity();
        let c = Vector3::zeros();
        let mut est = NormalEstimator::new(
            NormalConfig {
                forget_time_s: forget,
                ..NormalConfig::default()
            },
            None,
        );
        let mut last = None;
        for k in 0..400 {
            let t = f64::from(k) * dt;
            let n = UnitQuaternion::from_scaled_axis(omega * t) * n0;
            let (a, p) = stripe_dir(&sheets[0], &q, &c, &n, 0.35);
            let (b, _) = stripe_dir(&sheets[1], &q, &c, &n, 0.35);
            last = est.update(t, &q, &[a, b], &p).map(|e| (e, n));
        }
        let (e, now) = last.unwrap();
        let f = (-dt / forget).exp();
        let expected_age = dt * f / (1.0 - f);
        assert!(
            (e.mean_age_s - expected_age).abs() < 1e-6,
            "mean age {} s against {expected_age} s",
            e.mean_age_s
        );
        let raw = e.normal_in_world.angle(&now);
        let led = (UnitQuaternion::from_scaled_axis(omega * e.mean_age_s) * e.normal_in_world)
            .angle(&now);
        assert!(
            (raw - 0.2 * expected_age).abs() < 2e-4,
            "lag {raw} rad against {}",
            0.2 * expected_age
        );
        assert!(led < 2e-5, "turned by the mean age: {led} rad off");
    }
}
