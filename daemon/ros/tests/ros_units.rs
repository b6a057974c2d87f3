//! reach-ros's pure parts (geometry, the TF tree, the command forwarder,
//! the config), each against values computed by hand. Run with
//! `cargo test --workspace --release --test ros_units`.

mod geometry {
    use reach_ros::geometry::*;

    const H: f64 = std::f64::consts::FRAC_1_SQRT_2;

    fn close(a: &[f64], b: &[f64]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    #[test]
    fn composition_by_hand() {
        // 90° about z, then a point on the child's x axis lands on y.
        let a = Rigid {
            rotation_wxyz: [H, 0.0, 0.0, H],
            translation_m: [1.0, 0.0, 0.0],
        };
        let b = Rigid {
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation_m: [2.0, 0.0, 0.0],
        };
        let c = a.then(&b);
        assert!(close(&c.translation_m, &[1.0, 2.0, 0.0]), "{c:?}");
        let i = c.then(&c.inverse());
        assert!(close(&i.translation_m, &[0.0; 3]));
        assert!(close(&i.rotation_wxyz, &[1.0, 0.0, 0.0, 0.0]));
    }

    #[test]
    fn lever_arm_by_hand() {
        // Mount: camera 0.1 m along the end effector's z, no rotation. A pure
        // rotation of the camera about its own x at 1 rad/s: the end
        // effector's origin must move at −ω × r = −(1,0,0) × (0,0,0.1) =
        // (0, 0.1, 0) so that the camera's origin stays put.
        let mount = Rigid {
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation_m: [0.0, 0.0, 0.1],
        };
        let (v, w) = ee_twist_for_camera(&mount, [0.0; 3], [1.0, 0.0, 0.0]);
        assert!(close(&v, &[0.0, 0.1, 0.0]), "{v:?}");
        assert!(close(&w, &[1.0, 0.0, 0.0]));
    }

    #[test]
    fn body_twist_recovers_a_constant_twist() {
        let a = Rigid::IDENTITY;
        // 0.01 rad about z in 0.01 s: 1 rad/s; 1 mm along x: 0.1 m/s.
        let half = 0.005_f64;
        let b = Rigid {
            rotation_wxyz: [half.cos(), 0.0, 0.0, half.sin()],
            translation_m: [0.001, 0.0, 0.0],
        };
        let (v, w) = body_twist(&a, &b, 0.01);
        assert!(
            (v[0] - 0.1).abs() < 1e-9 && (w[2] - 1.0).abs() < 1e-9,
            "{v:?} {w:?}"
        );
    }
}

mod tf {
    use reach_ros::msg::TransformStamped;
    use reach_ros::msg::{Header, Quaternion, Time, Transform, Vector3};
    use reach_ros::tf::*;

    fn tf(parent: &str, child: &str, xyz: [f64; 3], q_xyzw: [f64; 4], ns: i64) -> TransformStamped {
        TransformStamped {
            header: Header {
                stamp: Time::from_ns(ns),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3::from(xyz),
                rotation: Quaternion {
                    x: q_xyzw[0],
                    y: q_xyzw[1],
                    z: q_xyzw[2],
                    w: q_xyzw[3],
                },
            },
        }
    }

    const I: [f64; 4] = [0.0, 0.0, 0.0, 1.0];
    const NOW: i64 = 1_700_000_000_000_000_000;
    const AGE: i64 = 100_000_000;

    #[test]
    fn a_chain_composes_and_is_stamped_by_its_dynamic_link() {
        let mut t = TfTree::new();
        t.insert(
            &tf("base_link", "tool0", [1.0, 0.0, 0.0], I, NOW - 5),
            false,
        )
        .unwrap();
        t.insert(&tf("tool0", "cam", [0.0, 0.0, 0.5], I, 0), true)
            .unwrap();
        let l = t.lookup("base_link", "cam", NOW, AGE).unwrap();
        assert_eq!(l.transform.translation_m, [1.0, 0.0, 0.5]);
        assert_eq!(l.stamp_ns, Some(NOW - 5));
        // The other way round is the inverse.
        let back = t.lookup("cam", "base_link", NOW, AGE).unwrap();
        assert_eq!(back.transform.translation_m, [-1.0, 0.0, -0.5]);
    }

    #[test]
    fn stale_missing_future_and_bad_input_are_refused() {
        let mut t = TfTree::new();
        t.insert(&tf("base_link", "tool0", [0.0; 3], I, NOW - 2 * AGE), false)
            .unwrap();
        assert!(matches!(
            t.lookup("base_link", "cam", NOW, AGE),
            Err(TfError::Missing { .. })
        ));
        t.insert(&tf("tool0", "cam", [0.0; 3], I, 0), true).unwrap();
        assert!(matches!(
            t.lookup("base_link", "cam", NOW, AGE),
            Err(TfError::Stale { .. })
        ));
        t.insert(&tf("base_link", "tool0", [0.0; 3], I, NOW + 2 * AGE), false)
            .unwrap();
        assert!(matches!(
            t.lookup("base_link", "cam", NOW, AGE),
            Err(TfError::Future { .. })
        ));
        assert!(matches!(
            t.insert(&tf("cam", "base_link", [0.0; 3], I, NOW), false),
            Err(TfError::Cycle { .. })
        ));
        assert!(matches!(
            t.insert(&tf("a", "b", [f64::NAN, 0.0, 0.0], I, NOW), false),
            Err(TfError::Malformed { .. })
        ));
        assert!(matches!(
            t.insert(&tf("a", "b", [0.0; 3], [0.0, 0.0, 0.0, 2.0], NOW), false),
            Err(TfError::Malformed { .. })
        ));
        assert!(matches!(
            t.insert(&tf("a", "a", [0.0; 3], I, NOW), false),
            Err(TfError::BadFrames { .. })
        ));
    }
}

mod command {
    use ipc_types::{COMMAND_HALT, COMMAND_VALID, Header, Twist, TwistCommand};
    use reach_ros::command::*;
    use reach_ros::counters::Event;
    use reach_ros::geometry::Rigid;

    fn cmd(seq: u64, flags: u32, v: [f64; 3], w: [f64; 3]) -> TwistCommand {
        TwistCommand {
            header: Header::new(seq, 0, 0),
            twist_in_camera: Twist {
                linear_m_s: v,
                angular_rad_s: w,
            },
            flags,
            ..TwistCommand::default()
        }
    }

    // The forwarder takes the transforms as a fallible lookup.
    #[allow(clippy::unnecessary_wraps)]
    fn mount() -> Result<Mount, ()> {
        Ok(Mount {
            camera_in_ee: Rigid {
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                translation_m: [0.0, 0.0, 0.1],
            },
            ee_in_command: Rigid::IDENTITY,
        })
    }

    #[test]
    fn halts_once_never_repeats_and_refuses_late_commands() {
        let mut f = Forwarder::new();
        let go = cmd(1, COMMAND_VALID, [0.1, 0.0, 0.0], [0.0; 3]);
        assert_eq!(
            f.on_command(&go, 0, 10, mount),
            Out::Twist([0.1, 0.0, 0.0], [0.0; 3])
        );
        assert_eq!(
            f.on_command(&go, 0, 10, mount),
            Out::Nothing(Event::CommandOld)
        );
        let halt = |s| cmd(s, COMMAND_VALID | COMMAND_HALT, [0.0; 3], [0.0; 3]);
        assert_eq!(
            f.on_command(&halt(2), 0, 10, mount),
            Out::Zero(Event::HaltSent)
        );
        assert_eq!(
            f.on_command(&halt(3), 0, 10, mount),
            Out::Nothing(Event::HaltSent)
        );
        let late = cmd(4, COMMAND_VALID, [0.1, 0.0, 0.0], [0.0; 3]);
        assert_eq!(
            f.on_command(&late, 11, 10, mount),
            Out::Nothing(Event::CommandLate)
        );
        let nan = cmd(5, COMMAND_VALID, [f64::NAN, 0.0, 0.0], [0.0; 3]);
        assert_eq!(
            f.on_command(&nan, 0, 10, mount),
            Out::Nothing(Event::CommandMalformed)
        );
        let go = cmd(6, COMMAND_VALID, [0.0; 3], [1.0, 0.0, 0.0]);
        assert_eq!(
            f.on_command(&go, 0, 10, mount),
            Out::Twist([0.0, 0.1, 0.0], [1.0, 0.0, 0.0])
        );
        let go = cmd(7, COMMAND_VALID, [0.0; 3], [1.0, 0.0, 0.0]);
        assert_eq!(
            f.on_command(&go, 0, 10, || Err::<Mount, ()>(())),
            Out::Zero(Event::CommandNoTransform)
        );
    }
}

mod config {
    use reach_ros::config::*;

    #[test]
    fn the_shipped_example_parses_to_the_defaults() {
        let text = include_str!("../../../config/ros.toml");
        assert_eq!(RosConfig::parse(text).unwrap(), RosConfig::defaults());
        assert_eq!(RosConfig::parse("").unwrap(), RosConfig::defaults());
    }

    #[test]
    fn every_bad_key_is_named() {
        for (text, key) in [
            ("namespace = \"a/b\"", "namespace"),
            ("[node]\nname = \"9x\"", "node.name"),
            ("[node]\nname = \"a/b\"", "node.name"),
            ("[node]\nros_namespace = \"cell\"", "node.ros_namespace"),
            ("[node]\ndomain_id = 233", "node.domain_id"),
            ("[node]\ndomain_id = -1", "node.domain_id"),
            ("[node]\nservice_mapping = \"x\"", "node.service_mapping"),
            ("[topics]\ntwist = \"rel\"", "topics.twist"),
            ("[topics]\ntf = \"/a//b\"", "topics.tf"),
            ("[topics]\ntf_static = 3", "topics.tf_static"),
            ("[topics]\nstatus = \"/s/\"", "topics.status"),
            ("[frames]\nbase = \"\"", "frames.base"),
            ("[frames]\nend_effector = \"a b\"", "frames.end_effector"),
            ("[frames]\ncamera = \"base_link\"", "frames.camera"),
            ("[frames]\ncommand = \"\"", "frames.command"),
            ("[qos]\ndepth = 0", "qos.depth"),
            (
                "[qos]\ntf_reliability = \"sometimes\"",
                "qos.tf_reliability",
            ),
            ("[timing]\ntf_max_age_s = 0", "timing.tf_max_age_s"),
            (
                "[timing]\ncommand_max_age_s = 2",
                "timing.command_max_age_s",
            ),
            ("[timing]\nstatus_hz = -1", "timing.status_hz"),
            (
                "[timing]\ncontrol_timeout_s = nan",
                "timing.control_timeout_s",
            ),
            ("[services]\ncontrol = 1", "services.control"),
            ("[services]\nstatus = \"yes\"", "services.status"),
            ("[servo]\nintegration = 1", "servo.integration"),
            ("[servo]\nnode = \"x\"", "servo.node"),
            ("colour = 1", "colour"),
            ("[node]\nport = 1", "node.port"),
        ] {
            let e = RosConfig::parse(text).unwrap_err();
            assert_eq!(e.key, key, "{text}: {e}");
        }
    }
}

mod status {
    use ipc_types::{FaceMotionStatus, ServoState, ServoStatus};
    use reach_ros::counters::Counters;
    use reach_ros::status::diagnostic;

    fn value<'a>(d: &'a reach_ros::msg::DiagnosticStatus, key: &str) -> &'a str {
        d.values
            .iter()
            .find(|kv| kv.key == key)
            .map_or_else(|| panic!("no {key} in {d:?}"), |kv| kv.value.as_str())
    }

    #[test]
    fn the_faces_motion_is_in_the_status_per_sheet() {
        let status = ServoStatus {
            state: ServoState::Unreachable as u32,
            sheet_count: 2,
            face_motion: FaceMotionStatus {
                settled: 1,
                sliding_observable: 0b10,
                normal_velocity_m_s: -0.05,
                angular_velocity_rad_s: [0.0, 0.125, 0.0],
                spin_rad_s: -0.03125,
                feedforward_v_m_s: [0.5, 0.25, -0.5],
                feedforward_w_rad_s: [0.0, 0.125, 0.0],
                sliding_rate_m_s: [0.0, 0.0625],
                centre_offset_m: [0.0, -0.001],
                centring_v_m_s: [0.0, 0.0, 0.25],
                rejected: 7,
                resets: 2,
                unreachable_steps: 555,
                ..FaceMotionStatus::default()
            },
            ..ServoStatus::default()
        };
        let d = diagnostic("/reach", "reach", Some(&status), &Counters::default());
        assert_eq!(d.message, "Unreachable");
        for (key, expected) in [
            ("face_motion_settled", "1"),
            ("face_normal_velocity_m_s", "-0.05"),
            ("face_angular_velocity_rad_s", "0,0.125,0"),
            ("face_spin_rad_s", "-0.03125"),
            ("face_sliding_observable", "2"),
            ("face_sliding_rate_m_s", "0,0.0625"),
            ("face_centre_offset_m", "0,-0.001"),
            ("feedforward_in_camera", "0.5,0.25,-0.5,0,0.125,0"),
            ("centring_v_m_s", "0,0,0.25"),
            ("face_motion_rejected", "7"),
            ("face_motion_resets", "2"),
            ("unreachable_steps", "555"),
        ] {
            assert_eq!(value(&d, key), expected, "{key}");
        }
    }
}
