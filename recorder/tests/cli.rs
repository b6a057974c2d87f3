//! reach-rec's command line: `replay` of a missing or foreign file exits 2
//! with the file named; bad arguments exit 2. (Being an integration test of
//! this package also makes `cargo test --workspace` build the `reach-rec`
//! binary the process tests start.)

use std::process::Command;

fn rec(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_reach-rec"))
        .args(args)
        .output()
        .expect("run reach-rec")
}

#[test]
fn replay_of_an_unreadable_file_exits_2_naming_it() {
    let out = rec(&["replay", "/nonexistent/run.mcap"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/run.mcap"));
    let junk = std::env::temp_dir().join(format!("reach-rec-cli-{}.mcap", std::process::id()));
    std::fs::write(&junk, b"\x89MCAP0\r\n but then garbage").unwrap();
    let out = rec(&["replay", junk.to_str().unwrap()]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn bad_arguments_exit_2() {
    let out = rec(&["--max-bytes", "lots"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("max-bytes"));
}
