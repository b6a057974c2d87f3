//! The robot from TF (issue 25): a small transform tree fed by `/tf` and
//! `/tf_static`, and the lookup of one frame in another through it.
//!
//! Each child frame has one parent (a tree, as tf2 requires). A lookup walks
//! both frames up to the root and composes the two paths; the result is
//! stamped with the oldest dynamic transform on the path (static ones are
//! timeless), and a path whose oldest dynamic transform is older than the
//! configured age is stale: the caller publishes nothing from it. Bad input
//! is refused with its own [`TfError`] and never stored: a non-finite or
//! non-unit transform, an empty frame, a frame that is its own parent, a
//! parent change that would close a cycle.

use crate::geometry::{Rigid, norm4, normalized};
use crate::msg::TransformStamped;
use std::collections::HashMap;

/// How far a unit quaternion's norm may be from 1 (tf2 normalises within
/// about this much; beyond it the sender has a bug).
const UNIT_TOLERANCE: f64 = 1e-3;

/// The longest path a lookup walks: deeper is treated as a cycle.
const MAX_DEPTH: usize = 64;

/// Why a transform was refused or a lookup failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TfError {
    /// Non-finite numbers or a quaternion far from unit norm.
    #[error("transform {parent} → {child}: not a rigid transform (non-finite or non-unit)")]
    Malformed {
        /// Parent frame.
        parent: String,
        /// Child frame.
        child: String,
    },
    /// An empty frame name, or a frame that is its own parent.
    #[error("transform `{parent}` → `{child}`: bad frame names")]
    BadFrames {
        /// Parent frame.
        parent: String,
        /// Child frame.
        child: String,
    },
    /// Accepting it would close a loop in the tree.
    #[error("transform {parent} → {child} would close a cycle in the tree")]
    Cycle {
        /// Parent frame.
        parent: String,
        /// Child frame.
        child: String,
    },
    /// No path between the frames (a transform, often a static one, is missing).
    #[error("no transform from {target} to {frame}: the tree does not connect them")]
    Missing {
        /// The frame the answer is expressed in.
        target: String,
        /// The frame looked up.
        frame: String,
    },
    /// The path's oldest dynamic transform is too old.
    #[error("transform from {target} to {frame} is stale: {age_ms:.1} ms old")]
    Stale {
        /// The frame the answer is expressed in.
        target: String,
        /// The frame looked up.
        frame: String,
        /// Its age.
        age_ms: f64,
    },
    /// A stamp ahead of this host's clock by more than the age limit: the
    /// sender's clock (or this one) jumped.
    #[error("transform from {target} to {frame} is stamped {ahead_ms:.1} ms in the future")]
    Future {
        /// The frame the answer is expressed in.
        target: String,
        /// The frame looked up.
        frame: String,
        /// How far ahead.
        ahead_ms: f64,
    },
}

#[derive(Debug, Clone)]
struct Edge {
    parent: String,
    child_in_parent: Rigid,
    stamp_ns: i64,
    is_static: bool,
}

/// A looked-up transform: `source_in_target`, stamped (ROS time, ns) with
/// its oldest dynamic transform (`None`: all static).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lookup {
    /// The transform.
    pub transform: Rigid,
    /// The stamp, ns of ROS time; `None` when every link is static.
    pub stamp_ns: Option<i64>,
}

/// The transform tree.
#[derive(Debug, Default)]
pub struct TfTree {
    edges: HashMap<String, Edge>,
}

impl TfTree {
    /// An empty tree.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Stores one transform (the newest per child wins; a static one is
    /// replaced only by another static one's newer stamp or any dynamic one).
    ///
    /// # Errors
    /// Why it was refused; the tree is unchanged then.
    pub fn insert(&mut self, t: &TransformStamped, is_static: bool) -> Result<(), TfError> {
        let parent = t.header.frame_id.trim_start_matches('/');
        let child = t.child_frame_id.trim_start_matches('/');
        if parent.is_empty() || child.is_empty() || parent == child {
            return Err(TfError::BadFrames {
                parent: parent.to_string(),
                child: child.to_string(),
            });
        }
        let r = t.transform.rotation;
        let q = [r.w, r.x, r.y, r.z];
        let p: [f64; 3] = t.transform.translation.into();
        if !q.iter().chain(p.iter()).all(|v| v.is_finite())
            || (norm4(q) - 1.0).abs() > UNIT_TOLERANCE
        {
            return Err(TfError::Malformed {
                parent: parent.to_string(),
                child: child.to_string(),
            });
        }
        // Would `child` become its own ancestor? Walk up from the parent.
        let mut at = parent;
        for _ in 0..MAX_DEPTH {
            if at == child {
                return Err(TfError::Cycle {
                    parent: parent.to_string(),
                    child: child.to_string(),
                });
            }
            match self.edges.get(at) {
                Some(e) => at = &e.parent,
                None => break,
            }
        }
        let stamp_ns = t.header.stamp.to_ns();
        if let Some(old) = self.edges.get(child)
            && old.parent == parent
            && !is_static
            && !old.is_static
            && stamp_ns < old.stamp_ns
        {
            // An older dynamic transform arriving late: keep the newer.
            return Ok(());
        }
        self.edges.insert(
            child.to_string(),
            Edge {
                parent: parent.to_string(),
                child_in_parent: Rigid {
                    rotation_wxyz: normalized(q),
                    translation_m: p,
                },
                stamp_ns,
                is_static,
            },
        );
        Ok(())
    }

    /// `frame` in the root of its tree, with the root's name and the
    /// frames on the way (from `frame` up to the root).
    fn to_root(&self, frame: &str) -> (Rigid, String, Vec<String>) {
        let mut t = Rigid::IDENTITY;
        let mut at = frame.to_string();
        let mut path = vec![at.clone()];
        for _ in 0..MAX_DEPTH {
            let Some(e) = self.edges.get(&at) else { break };
            t = e.child_in_parent.then(&t);
            at.clone_from(&e.parent);
            path.push(at.clone());
        }
        (t, at, path)
    }

    /// `source` in `target`, judged at `now_ns` (ROS time) against
    /// `max_age_ns`.
    ///
    /// # Errors
    /// Missing, stale or future transforms.
    pub fn lookup(
        &self,
        target: &str,
        source: &str,
        now_ns: i64,
        max_age_ns: i64,
    ) -> Result<Lookup, TfError> {
        let (s_in_root, s_root, s_path) = self.to_root(source);
        let (t_in_root, t_root, t_path) = self.to_root(target);
        if s_root != t_root {
            return Err(TfError::Missing {
                target: target.to_string(),
                frame: source.to_string(),
            });
        }
        // Only the links below the common ancestor count for the stamp: the
        // shared part cancels out. Recompute the stamps over the two
        // branches.
        let common = s_path
            .iter()
            .find(|f| t_path.contains(f))
            .cloned()
            .unwrap_or(s_root);
        let branch_stamp = |path: &[String]| {
            path.iter()
                .take_while(|f| **f != common)
                .filter_map(|f| self.edges.get(f))
                .filter(|e| !e.is_static)
                .map(|e| e.stamp_ns)
                .min()
        };
        let stamp = match (branch_stamp(&s_path), branch_stamp(&t_path)) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        if let Some(stamp) = stamp {
            let age = now_ns - stamp;
            if age > max_age_ns {
                return Err(TfError::Stale {
                    target: target.to_string(),
                    frame: source.to_string(),
                    age_ms: age as f64 * 1e-6,
                });
            }
            if -age > max_age_ns {
                return Err(TfError::Future {
                    target: target.to_string(),
                    frame: source.to_string(),
                    ahead_ms: -age as f64 * 1e-6,
                });
            }
        }
        Ok(Lookup {
            transform: t_in_root.inverse().then(&s_in_root),
            stamp_ns: stamp,
        })
    }
}
