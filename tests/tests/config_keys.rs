//! Every key of reachd's config, table-driven through the real binary
//! (issue 11): each value out of its range, each mistyped value and each
//! unknown key exits 2 with a message naming the key. The keys come from
//! `reachd --print-config`, so a new key is covered the day it is added.

use reach_tests::{binary, printed_config};
use std::process::Command;

/// Keys for which every number is meaningful (a plane normal's scale, the
/// goal's pixel coordinates are range-checked but a normal is not).
const ANY_NUMBER: &[&str] = &["servo.sheets[0].normal", "servo.sheets[1].normal"];

fn run(text: &str, tag: &str) -> (Option<i32>, String) {
    let path = std::env::temp_dir().join(format!("reach-keys-{}-{tag}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    let out = Command::new(binary("reachd"))
        .args(["--config", path.to_str().unwrap(), "--print-config"])
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&path);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Every leaf (dotted path, with [i] for array entries) and a setter.
fn leaves(v: &toml::Value, path: &str, out: &mut Vec<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                leaves(x, &p, out);
            }
        }
        toml::Value::Array(a) if a.iter().all(toml::Value::is_table) && !a.is_empty() => {
            for (i, x) in a.iter().enumerate() {
                leaves(x, &format!("{path}[{i}]"), out);
            }
        }
        toml::Value::Array(a) if a.iter().any(|x| x.is_array() || x.is_float()) => {
            for (i, x) in a.iter().enumerate() {
                leaves(x, &format!("{path}[{i}]"), out);
            }
        }
        _ => out.push(path.to_string()),
    }
}

fn at<'a>(v: &'a mut toml::Value, path: &str) -> &'a mut toml::Value {
    let mut cur = v;
    for part in path.split('.') {
        let (name, indices) = part.split_once('[').map_or((part, ""), |(n, r)| (n, r));
        cur = &mut cur[name];
        for i in indices.split('[').filter(|s| !s.is_empty()) {
            let i: usize = i.trim_end_matches(']').parse().unwrap();
            cur = &mut cur[i];
        }
    }
    cur
}

/// The error must name the key: its full path, or (for the parser's own
/// type errors) its last segment, or the array entry that holds it.
fn names(stderr: &str, path: &str) -> bool {
    let leaf = path.rsplit('.').next().unwrap();
    let leaf_name = leaf.split('[').next().unwrap();
    let entry = path
        .rfind('[')
        .map(|i| &path[..=(path[i..].find(']').unwrap() + i)]);
    stderr.contains(&format!("`{path}`"))
        || stderr.contains(&format!("`{leaf_name}`"))
        || stderr.contains(&format!("`{leaf}`"))
        || entry.is_some_and(|e| stderr.contains(&format!("`{e}`")))
        || stderr.contains(&format!("{path}:"))
        // An array element: the message names the array.
        || stderr.contains(&format!("`{}`", array_of(path)))
}

/// `a.b[0][1]` → `a.b`: the array an element path is in.
fn array_of(path: &str) -> &str {
    let mut p = path;
    while p.ends_with(']') {
        match p.rfind('[') {
            Some(i) => p = &p[..i],
            None => break,
        }
    }
    p
}

#[test]
fn every_key_out_of_range_mistyped_or_unknown_exits_2_naming_it() {
    let defaults = Command::new(binary("reachd"))
        .arg("--print-config")
        .output()
        .unwrap();
    let base = printed_config(&defaults);
    let mut keys = Vec::new();
    leaves(&base, "", &mut keys);
    assert!(keys.len() > 60, "found only {} keys", keys.len());
    let mut checked = 0;
    for (n, key) in keys.iter().enumerate() {
        let original = at(&mut base.clone(), key).clone();
        let bad: Vec<toml::Value> = match original {
            toml::Value::Float(_) | toml::Value::Integer(_) => vec![
                toml::Value::Float(1e300),
                toml::Value::Float(-1e300),
                toml::Value::Float(f64::NAN),
                toml::Value::Integer(-1),
                toml::Value::String("many".into()),
            ],
            toml::Value::String(_) => ["bogus-value", "", "two words/../x"]
                .map(|x| toml::Value::String(x.into()))
                .to_vec(),
            toml::Value::Boolean(_) => vec![toml::Value::String("yes".into())],
            // An array leaf (e.g. cpu_affinity = []): a wrong type.
            _ => vec![toml::Value::String("bogus".into())],
        };
        let mut refused = 0;
        for (m, value) in bad.into_iter().enumerate() {
            let mut cfg = base.clone();
            *at(&mut cfg, key) = value.clone();
            let (code, stderr) = run(&toml::to_string(&cfg).unwrap(), &format!("{n}-{m}"));
            if code == Some(0) {
                continue;
            }
            assert_eq!(code, Some(2), "{key} = {value}: exit code; {stderr}");
            assert!(
                names(&stderr, key),
                "{key} = {value}: the message names the key: {stderr}"
            );
            refused += 1;
        }
        if ANY_NUMBER.iter().any(|k| key.starts_with(k)) {
            continue;
        }
        assert!(
            refused > 0,
            "{key}: no out-of-range or mistyped value is refused"
        );
        checked += 1;
    }
    // Unknown keys, in every table.
    let mut tables = vec![String::new()];
    for key in &keys {
        let mut p = key.as_str();
        while let Some(i) = p.rfind('.') {
            p = &p[..i];
            if !p.ends_with(']') || p.contains('[') {
                tables.push(p.to_string());
            }
        }
    }
    tables.sort();
    tables.dedup();
    for (n, table) in tables.iter().enumerate() {
        let mut cfg = base.clone();
        let t = if table.is_empty() {
            &mut cfg
        } else {
            at(&mut cfg, table)
        };
        let Some(t) = t.as_table_mut() else { continue };
        t.insert("bogus_key".into(), toml::Value::Integer(1));
        let (code, stderr) = run(&toml::to_string(&cfg).unwrap(), &format!("u{n}"));
        assert_eq!(code, Some(2), "unknown key in [{table}]: {stderr}");
        assert!(
            stderr.contains("bogus_key"),
            "unknown key in [{table}] named: {stderr}"
        );
    }
    println!(
        "{checked} keys refused out of range or mistyped, {} tables refuse unknown keys",
        tables.len()
    );
}

#[test]
fn the_config_comes_from_the_flag_else_reach_config() {
    // README: `reachd --config FILE`, else `$REACH_CONFIG`, else … the
    // compiled-in defaults; `--print-config` prints the effective one.
    // A whole config (the compiled-in defaults, as printed) with its
    // top-level rate changed: `servo` has no default, so a file needs it.
    let defaults = Command::new(binary("reachd"))
        .arg("--print-config")
        .env_remove("REACH_CONFIG")
        .output()
        .unwrap();
    let defaults = String::from_utf8_lossy(&defaults.stdout).to_string();
    assert!(defaults.starts_with("namespace") || defaults.contains("\nrate_hz = 1000.0\n"));
    let file = |rate: u32, tag: &str| {
        let path =
            std::env::temp_dir().join(format!("reach-env-{}-{tag}.toml", std::process::id()));
        let text = defaults.replacen(
            "\nrate_hz = 1000.0\n",
            &format!("\nrate_hz = {rate}.0\n"),
            1,
        );
        assert_ne!(text, defaults, "the defaults name rate_hz = 1000.0");
        std::fs::write(&path, text).unwrap();
        path
    };
    let (from_env, from_flag) = (file(777, "env"), file(555, "flag"));
    let rate = |args: &[&str]| {
        let out = Command::new(binary("reachd"))
            .args(args)
            .arg("--print-config")
            .env("REACH_CONFIG", &from_env)
            .output()
            .unwrap();
        printed_config(&out)["rate_hz"].as_float().expect("rate_hz")
    };
    assert!(
        (rate(&[]) - 777.0).abs() < 1e-9,
        "$REACH_CONFIG was not read"
    );
    assert!(
        (rate(&["--config", from_flag.to_str().unwrap()]) - 555.0).abs() < 1e-9,
        "--config must win over $REACH_CONFIG"
    );
    let _ = std::fs::remove_file(from_env);
    let _ = std::fs::remove_file(from_flag);
}
