//! `reach-bench`: benchmarks that run reach's real processes.
//!
//! `reach-bench compare [--cases N] [--seed S] [--tune]` is the paper's
//! comparison, fairly (bench/results/compare.md).
//! `reach-bench intrinsics [--cases N] [--seed S]` is unknown intrinsics:
//! the self-calibration's acquisition time, σ̂ error and Cramér–Rao bound
//! beside the known-intrinsics run and the paper's adaptive law.
//! `reach-bench camera [--cases N]` is reach-cam from images (issue 24):
//! sub-pixel accuracy against the renderer's truth, extraction time against
//! a memory floor, the closed loop and its latency through real processes.
//! `reach-bench calibrate [--rigs N]` is `reach calibrate` on random rigs
//! (issue 27), graded against the emulator's truth, with reaches after it.
//! `reach-bench soak [--minutes M]` runs the cell with the recorder and
//! reports RSS growth, misses, rejections, recorder gaps and allocations.
//! `reach-bench latency [--seconds S] [--rate HZ] [--trigger timer|sample|spin]`
//! measures sample-to-command latency of reachd between real processes,
//! beside the floors (raw iceoryx2 ping-pong, an absolute-deadline sleep
//! loop, cyclictest when installed) and the alternative (a Unix datagram
//! socket) in the same run. The hidden `peer-*` and `sleep-floor`
//! subcommands are the other ends it spawns.

mod bridge;
mod calibrate;
mod camera;
mod camera_cell;
mod camera_gige;
mod camera_report;
mod compare;
mod intrinsics;
mod latency;
mod moving;
mod peers;
mod plot;
mod pool;
mod ros;
mod soak;
mod stats;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "reach-bench", about = "reach's process-level benchmarks")]
struct Args {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Sample-to-command latency of reachd against its floors.
    Latency {
        /// Seconds of realtime servoing per trigger mode (floors: half).
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Sensor and loop rate, Hz.
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        /// Measure only this trigger mode (default: timer and sample).
        #[arg(long, value_parser = ["timer", "sample", "spin"])]
        trigger: Option<String>,
        /// Where latency.json, latency.md and latency.png go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// The whole cell in realtime with the recorder for a while: RSS,
    /// deadline misses, rejected samples, recorder gaps, loop allocations.
    Soak {
        /// Minutes of soak (after a 15 s warm-up).
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
        /// Where soak.json and soak.md go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// The paper's Table 3, fairly: every controller on `paper`, `workcell`
    /// and N seeded random workcell cases, in lockstep, on all cores.
    Compare {
        /// Random workcell cases (besides `paper` and `workcell`).
        #[arg(long, default_value_t = 100)]
        cases: usize,
        /// First seed of the random cases.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Sweep the baselines' settings on tuning seeds instead (writes tuning.md).
        #[arg(long)]
        tune: bool,
        /// Where compare.md, compare.json and the plots go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// Unknown intrinsics: `paper` and N random workcell cases 30 % off,
    /// known / self-calibrated / the paper's adaptive law, in lockstep.
    Intrinsics {
        /// Random workcell cases (besides `paper`).
        #[arg(long, default_value_t = 20)]
        cases: usize,
        /// First seed of the random cases.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where intrinsics.md and intrinsics.json go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// Status latency through reach-bridge over Zenoh beside iceoryx2, and
    /// the bridge's CPU at 50 Hz and at full rate.
    Bridge {
        /// Seconds measured per bridge rate.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Where bridge.json and bridge.md go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// reach-cam from images (issue 24): sub-pixel accuracy against the
    /// renderer's truth, extraction time against a memory floor, realtime
    /// latency and the closed loop through real processes beside peaks.
    Camera {
        /// Random workcell cases of the closed loop (besides `workcell`).
        #[arg(long, default_value_t = 100)]
        cases: usize,
        /// First seed of the random cases.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Rendered frames per accuracy condition.
        #[arg(long, default_value_t = 40)]
        frames: usize,
        /// Seconds of realtime per latency phase (4 phases).
        #[arg(long, default_value_t = 10.0)]
        latency_seconds: f64,
        /// Leave out the closed loop (part 3).
        #[arg(long)]
        skip_loop: bool,
        /// Where camera.md, camera.json and camera.png go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// `reach calibrate` on random rigs (issue 27), graded against the
    /// emulator's truth, and reaches on the calibrated, true and nominal rigs.
    Calibrate {
        /// Random rigs.
        #[arg(long, default_value_t = 20)]
        rigs: usize,
        /// First seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where calibrate.md and calibrate.json go (runs under calibrate-runs/).
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// Reaching and holding a moving face (issue 26): random-moving cases
    /// in lockstep, the laws with feed-forward beside the plain law.
    Moving {
        /// Random-moving cases.
        #[arg(long, default_value_t = 100)]
        cases: usize,
        /// The first case's seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where moving.md and moving.json go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// reach-ros against Cyclone DDS (issue 25): command → TwistStamped
    /// beside the Cyclone floor and reach-bridge's Zenoh, TF → RobotState,
    /// reach-ros's CPU, and reachd's loop with and without it.
    Ros {
        /// Seconds per measured phase.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Where ros.md and ros.json go.
        #[arg(long, default_value = "bench/results")]
        out: PathBuf,
    },
    /// The far end of the iceoryx2 ping-pong floor.
    #[command(hide = true)]
    PeerIpc {
        #[arg(long)]
        namespace: String,
        #[arg(long)]
        spin: bool,
    },
    /// The far end of the Unix datagram socket alternative.
    #[command(hide = true)]
    PeerUds {
        #[arg(long)]
        socket: PathBuf,
        #[arg(long)]
        reply: PathBuf,
    },
    /// An absolute-deadline sleep loop that does nothing: the wake-up floor.
    #[command(hide = true)]
    SleepFloor {
        #[arg(long)]
        rate: f64,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    let args = match reach_rt::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    let result = match args.command {
        Cmd::Latency {
            seconds,
            rate,
            trigger,
            out,
        } => {
            if !(seconds > 0.5 && (10.0..=5000.0).contains(&rate)) {
                eprintln!("reach-bench: --seconds must be > 0.5 and --rate within [10, 5000]");
                return ExitCode::from(2);
            }
            latency::run(seconds, rate, trigger.as_deref(), &out)
        }
        Cmd::Bridge { seconds, out } => {
            if !(seconds > 0.5 && seconds <= 3600.0) {
                eprintln!("reach-bench: --seconds must be within (0.5, 3600]");
                return ExitCode::from(2);
            }
            bridge::run(seconds, &out)
        }
        Cmd::Soak { minutes, out } => {
            if !(minutes > 0.0 && minutes <= 24.0 * 60.0) {
                eprintln!("reach-bench: --minutes must be within (0, 1440]");
                return ExitCode::from(2);
            }
            soak::run(minutes, &out)
        }
        Cmd::Compare {
            cases,
            seed,
            tune,
            out,
        } => {
            if !(1..=100_000).contains(&cases) {
                eprintln!("reach-bench: --cases must be within [1, 100000]");
                return ExitCode::from(2);
            }
            if tune {
                compare::tune(cases, &out)
            } else {
                compare::run(cases, seed, &out)
            }
        }
        Cmd::Intrinsics { cases, seed, out } => {
            if !(1..=10_000).contains(&cases) {
                eprintln!("reach-bench: --cases must be within [1, 10000]");
                return ExitCode::from(2);
            }
            intrinsics::run(cases, seed, &out)
        }
        Cmd::Camera {
            cases,
            seed,
            frames,
            latency_seconds,
            skip_loop,
            out,
        } => {
            if !(cases <= 10_000 && (1..=10_000).contains(&frames) && latency_seconds > 1.0) {
                eprintln!(
                    "reach-bench: --cases within [0, 10000], --frames within [1, 10000], --latency-seconds > 1"
                );
                return ExitCode::from(2);
            }
            let opts = camera_report::Options {
                cases,
                seed,
                frames,
                latency_seconds,
                skip_loop,
            };
            camera_report::run(&opts, &out)
        }
        Cmd::Calibrate { rigs, seed, out } => {
            if !(1..=1000).contains(&rigs) {
                eprintln!("reach-bench: --rigs within [1, 1000]");
                return ExitCode::from(2);
            }

            calibrate::run(rigs, seed, &out)
        }
        Cmd::Moving { cases, seed, out } => {
            if !(1..=10_000).contains(&cases) {
                eprintln!("reach-bench: --cases within [1, 10000]");
                return ExitCode::from(2);
            }
            moving::run(cases, seed, &out)
        }
        Cmd::Ros { seconds, out } => {
            if !(seconds > 1.0 && seconds <= 3600.0) {
                eprintln!("reach-bench: --seconds must be within (1, 3600]");
                return ExitCode::from(2);
            }
            ros::run(seconds, &out)
        }
        Cmd::PeerIpc { namespace, spin } => peers::ipc_peer(&namespace, spin),
        Cmd::PeerUds { socket, reply } => peers::uds_peer(&socket, &reply),
        Cmd::SleepFloor { rate, seconds, out } => peers::sleep_floor(rate, seconds, &out),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reach-bench: {e}");
            ExitCode::from(3)
        }
    }
}
