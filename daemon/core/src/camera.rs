//! The pinhole camera (method.md §1–2): intrinsics σ = (α_u, α_v, u0, v0)
//! and the conversions of points and lines between pixels and normalised coordinates.
//!
//! Points map by m = K⁻¹(u, v, 1)ᵀ; homogeneous lines map the other way,
//! ℓ_p = K⁻ᵀ ℓ_n, because ℓᵀm is preserved.

use crate::geometry::ImageLine;
use nalgebra::{Matrix3, Vector2, Vector3};

/// Pinhole intrinsics, pixels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Focal length along u, pixels.
    pub alpha_u: f64,
    /// Focal length along v, pixels.
    pub alpha_v: f64,
    /// Principal point u, pixels.
    pub u0: f64,
    /// Principal point v, pixels.
    pub v0: f64,
}

impl Intrinsics {
    /// From the σ vector (α_u, α_v, u0, v0).
    #[must_use]
    pub const fn from_array(s: [f64; 4]) -> Self {
        Self {
            alpha_u: s[0],
            alpha_v: s[1],
            u0: s[2],
            v0: s[3],
        }
    }

    /// The σ vector.
    #[must_use]
    pub const fn to_array(&self) -> [f64; 4] {
        [self.alpha_u, self.alpha_v, self.u0, self.v0]
    }

    /// Whether the focal lengths are positive and everything is finite.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.to_array().iter().all(|c| c.is_finite()) && self.alpha_u > 0.0 && self.alpha_v > 0.0
    }

    /// K.
    #[must_use]
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.alpha_u,
            0.0,
            self.u0,
            0.0,
            self.alpha_v,
            self.v0,
            0.0,
            0.0,
            1.0,
        )
    }

    /// K⁻ᵀ, which maps normalised line coefficients to pixel ones.
    #[must_use]
    pub fn inverse_transpose(&self) -> Matrix3<f64> {
        let (au, av) = (self.alpha_u, self.alpha_v);
        Matrix3::new(
            1.0 / au,
            0.0,
            0.0,
            0.0,
            1.0 / av,
            0.0,
            -self.u0 / au,
            -self.v0 / av,
            1.0,
        )
    }

    /// Normalised point (x, y) of pixel (u, v).
    #[must_use]
    pub fn pixel_to_normalised(&self, pixel: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(
            (pixel.x - self.u0) / self.alpha_u,
            (pixel.y - self.v0) / self.alpha_v,
        )
    }

    /// Pixel (u, v) of normalised point (x, y).
    #[must_use]
    pub fn normalised_to_pixel(&self, m: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.alpha_u * m.x + self.u0, self.alpha_v * m.y + self.v0)
    }

    /// Homogeneous pixel line ℓ_p = K⁻ᵀ ℓ_n.
    #[must_use]
    pub fn line_to_pixel_homogeneous(&self, l_normalised: &Vector3<f64>) -> Vector3<f64> {
        self.inverse_transpose() * l_normalised
    }

    /// Homogeneous normalised line ℓ_n = Kᵀ ℓ_p.
    #[must_use]
    pub fn line_to_normalised_homogeneous(&self, l_pixel: &Vector3<f64>) -> Vector3<f64> {
        self.matrix().transpose() * l_pixel
    }

    /// A normalised image line in pixels.
    #[must_use]
    pub fn line_to_pixel(&self, line: &ImageLine) -> Option<ImageLine> {
        ImageLine::from_homogeneous(&self.line_to_pixel_homogeneous(&line.homogeneous()))
            .map(|(l, _)| l)
    }

    /// A pixel image line in normalised coordinates.
    #[must_use]
    pub fn line_to_normalised(&self, line: &ImageLine) -> Option<ImageLine> {
        ImageLine::from_homogeneous(&self.line_to_normalised_homogeneous(&line.homogeneous()))
            .map(|(l, _)| l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics {
        alpha_u: 600.0,
        alpha_v: 580.0,
        u0: 320.0,
        v0: 240.0,
    };

    #[test]
    fn points_round_trip() {
        let p = Vector2::new(101.25, 433.5);
        let back = K.normalised_to_pixel(K.pixel_to_normalised(p));
        assert!((back - p).norm() < 1e-12);
    }

    #[test]
    fn a_line_maps_with_its_points() {
        let line = ImageLine {
            theta: 0.4,
            rho: 0.1,
        };
        let pixel_line = K.line_to_pixel(&line).unwrap();
        // Two points on the normalised line must lie on the pixel line.
        let (c, s) = (line.theta.cos(), line.theta.sin());
        for t in [-0.3, 0.2] {
            let m = Vector2::new(line.rho * c - t * s, line.rho * s + t * c);
            let p = K.normalised_to_pixel(m);
            let r = p.x * pixel_line.theta.cos() + p.y * pixel_line.theta.sin() - pixel_line.rho;
            assert!(r.abs() < 1e-9, "residual {r}");
        }
        let back = K.line_to_normalised(&pixel_line).unwrap();
        assert!((back.theta - line.theta).abs() < 1e-12 && (back.rho - line.rho).abs() < 1e-12);
    }

    #[test]
    fn paper_eq_36_37_agree_with_the_homogeneous_map() {
        // tan θ_p = (α_u/α_v) tan θ_n; ρ_p = u0 cos θ_p + v0 sin θ_p + α_u ρ_n cos θ_p / cos θ_n.
        let k = Intrinsics {
            alpha_u: 18.0,
            alpha_v: 16.0,
            u0: 10.0,
            v0: 10.0,
        };
        let n = ImageLine {
            theta: 0.3,
            rho: 0.2,
        };
        let p = k.line_to_pixel(&n).unwrap();
        assert!((p.theta.tan() - k.alpha_u / k.alpha_v * n.theta.tan()).abs() < 1e-12);
        let rho = k.u0 * p.theta.cos()
            + k.v0 * p.theta.sin()
            + k.alpha_u * n.rho * p.theta.cos() / n.theta.cos();
        assert!((rho - p.rho).abs() < 1e-12);
    }
}
