//! Property tests of the profile processing: arbitrary points never panic,
//! and whatever line comes out is finite with ρ ≥ 0.

use ipc_types::StripePoint;
use proptest::prelude::*;
use reach_core::profile::{ProfileConfig, ProfileError, ProfileProcessor};

fn any_coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2000.0..2000.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e300),
        1 => Just(-1e300),
        1 => Just(0.0),
        1 => any::<f64>(),
    ]
}

fn any_point() -> impl Strategy<Value = StripePoint> {
    (
        any_coordinate(),
        any_coordinate(),
        prop_oneof![Just(1.0f32), Just(0.0f32), any::<f32>()],
    )
        .prop_map(|(u, v, intensity)| StripePoint {
            u: u as f32,
            v: v as f32,
            intensity,
            flags: 0,
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn arbitrary_profiles_never_panic(points in prop::collection::vec(any_point(), 0..1100)) {
        let mut processor = ProfileProcessor::new(ProfileConfig::default());
        match processor.process(&points) {
            Ok(fit) => {
                prop_assert!(fit.line.theta.is_finite() && fit.line.rho.is_finite());
                prop_assert!(fit.line.rho >= 0.0);
                prop_assert!(fit.covariance.iter().all(|c| c.is_finite()));
            }
            Err(ProfileError::OverCapacity) => prop_assert!(points.len() > ipc_types::MAX_POINTS),
            Err(_) => {}
        }
    }

    #[test]
    fn duplicated_points_never_panic(u in -1e6..1e6f64, v in -1e6..1e6f64, n in 0usize..1024) {
        let points = vec![StripePoint { u: u as f32, v: v as f32, intensity: 1.0, flags: 0 }; n];
        let mut processor = ProfileProcessor::new(ProfileConfig::default());
        let result = processor.process(&points);
        prop_assert!(result.is_err(), "coincident points are not a line: {result:?}");
    }
}
