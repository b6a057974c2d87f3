//! Small dense linear algebra the control laws need (method.md §5), on fixed sizes only:
//! a cyclic Jacobi eigen-solver for symmetric matrices and the damped,
//! truncated pseudo-inverse built on it.
//!
//! Written out rather than taken from nalgebra's decompositions because
//! those need dimension trait bounds that do not compose with const
//! generics; Jacobi is also exactly reproducible, which replay relies on.

use nalgebra::{SMatrix, SVector};

/// Eigen-decomposition of a symmetric `a`: (eigenvalues, eigenvectors as
/// columns), unsorted.
#[must_use]
pub fn symmetric_eigen<const N: usize>(
    mut a: SMatrix<f64, N, N>,
) -> (SVector<f64, N>, SMatrix<f64, N, N>) {
    let mut v = SMatrix::<f64, N, N>::identity();
    for _sweep in 0..32 {
        let mut off = 0.0;
        let mut diag = 0.0;
        for p in 0..N {
            diag += a[(p, p)] * a[(p, p)];
            for q in p + 1..N {
                off += a[(p, q)] * a[(p, q)];
            }
        }
        if off <= 1e-30 * diag || off == 0.0 {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                let apq = a[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (akp, akq) = (a[(k, p)], a[(k, q)]);
                    a[(k, p)] = c * akp - s * akq;
                    a[(k, q)] = s * akp + c * akq;
                }
                for k in 0..N {
                    let (apk, aqk) = (a[(p, k)], a[(q, k)]);
                    a[(p, k)] = c * apk - s * aqk;
                    a[(q, k)] = s * apk + c * aqk;
                }
                for k in 0..N {
                    let (vkp, vkq) = (v[(k, p)], v[(k, q)]);
                    v[(k, p)] = c * vkp - s * vkq;
                    v[(k, q)] = s * vkp + c * vkq;
                }
            }
        }
    }
    (SVector::<f64, N>::from_fn(|i, _| a[(i, i)]), v)
}

/// J⁺ = (JᵀJ + μ²I)⁻¹Jᵀ restricted to J's numerical row space, and the
/// condition number of J over its `expected_rank` largest singular values.
/// μ² = `damping`² · σ_max², so the damping is relative to J's scale.
/// Directions with σ² below 1e-12 σ_max² are treated as the null space.
#[must_use]
pub fn damped_pinv<const R: usize, const C: usize>(
    j: &SMatrix<f64, R, C>,
    expected_rank: usize,
    damping: f64,
) -> (SMatrix<f64, C, R>, f64) {
    let (lambda, v) = symmetric_eigen(j.transpose() * j);
    let mut sorted = [0.0f64; C];
    for i in 0..C {
        sorted[i] = lambda[i].max(0.0);
    }
    sorted.sort_unstable_by(|a, b| b.total_cmp(a));
    let lambda_max = sorted[0];
    if !(lambda_max.is_finite() && lambda_max > 0.0) {
        return (SMatrix::zeros(), f64::INFINITY);
    }
    let k = expected_rank.clamp(1, C);
    let cond = if sorted[k - 1] > 1e-12 * lambda_max {
        (lambda_max / sorted[k - 1]).sqrt()
    } else {
        f64::INFINITY
    };
    let mu2 = damping * damping * lambda_max;
    let mut inner = SMatrix::<f64, C, C>::zeros();
    for i in 0..C {
        let l = lambda[i].max(0.0);
        if l > 1e-12 * lambda_max {
            let col = v.column(i);
            inner += col * col.transpose() / (l + mu2);
        }
    }
    (inner * j.transpose(), cond)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2x3, Matrix3, Matrix3x6};

    #[test]
    fn eigen_reconstructs_the_matrix() {
        let b = Matrix3x6::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 - 1.5 + 0.1 * j as f64);
        let a = b.transpose() * b;
        let (l, v) = symmetric_eigen(a);
        let back = v * nalgebra::SMatrix::<f64, 6, 6>::from_diagonal(&l) * v.transpose();
        assert!((back - a).norm() < 1e-10 * a.norm());
        assert!((v.transpose() * v - nalgebra::SMatrix::<f64, 6, 6>::identity()).norm() < 1e-12);
    }

    #[test]
    fn pinv_of_a_full_row_rank_matrix_is_a_right_inverse() {
        let j = Matrix2x3::new(1.0, 2.0, 0.5, -0.3, 0.1, 2.0);
        let (p, cond) = damped_pinv(&j, 2, 0.0);
        assert!((j * p - nalgebra::Matrix2::identity()).norm() < 1e-12);
        // cond = σ_max/σ_min from the 2×2 J Jᵀ's eigenvalues in closed form.
        let g = j * j.transpose();
        let (half_trace, det) = (0.5 * (g[(0, 0)] + g[(1, 1)]), g.determinant());
        let root = (half_trace * half_trace - det).sqrt();
        let expected = ((half_trace + root) / (half_trace - root)).sqrt();
        assert!(
            (cond - expected).abs() < 1e-9 * expected,
            "{cond} vs {expected}"
        );
        // Minimum norm: the solution lies in J's row space.
        let x = p * nalgebra::Vector2::new(1.0, -1.0);
        let null = j.row(0).transpose().cross(&j.row(1).transpose());
        assert!(x.dot(&null).abs() < 1e-12);
    }

    #[test]
    fn zero_and_rank_deficient_inputs_stay_finite() {
        let (p, cond) = damped_pinv(&Matrix3::<f64>::zeros(), 3, 1e-3);
        assert_eq!(p, Matrix3::zeros());
        assert!(cond.is_infinite());
        let j = Matrix3::new(1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let (p, cond) = damped_pinv(&j, 2, 1e-6);
        assert!(cond.is_infinite());
        // Rank one, J = (1, 2, 0)ᵀ e₁ᵀ: J⁺ = e₁ (1, 2, 0) / 5 by hand.
        let expected = Matrix3::new(0.2, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!((p - expected).norm() < 1e-9, "{p}");
    }
}
