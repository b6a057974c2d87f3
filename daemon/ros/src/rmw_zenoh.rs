//! rmw_zenoh's wire format (ROS 2's Zenoh middleware, `rmw_zenoh_cpp` of
//! Jazzy and later), as reach-ros speaks it with `node.middleware =
//! "zenoh"`. Pure: key expressions, liveliness tokens, attachments and CDR
//! payloads; the session is the binary's.
//!
//! - **Data keys** `<domain>/<name>/<type>/<hash>`: the fully qualified
//!   topic or service name without its leading slash, the DDS type name
//!   (`geometry_msgs::msg::dds_::TwistStamped_`; a service's is
//!   `std_srvs::srv::dds_::Trigger_`), and the type's REP 2016 hash
//!   (`RIHS01_` and 64 hex digits). Keys match exactly: a wrong hash is no
//!   communication, not a decoding error.
//! - **Liveliness tokens** announce every node and endpoint to the graph:
//!   `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/
//!   <namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, each `/` inside a
//!   part written `%`, an empty part `%`.
//! - **Attachments**: every sample, query and reply carries 33 bytes: the
//!   sequence number and the source time (ns since the epoch), each int64
//!   little-endian, then 16 (a one-byte length) and the writer's 16-byte
//!   GID, XXH3-128 of its liveliness token (low 64 bits first, each half
//!   little-endian).
//! - **Payloads** are CDR with the 4-byte encapsulation header (`00 01 00
//!   00`: little-endian).

use crate::msg::TypeName;
use serde::Serialize;
use serde::de::DeserializeOwned;

/// The liveliness tokens' admin space.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// A ROS 2 interface as rmw_zenoh names it on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interface {
    /// Package and name (`("geometry_msgs", "TwistStamped")`).
    pub name: TypeName,
    /// `true` for a service (`srv`), else a message (`msg`).
    pub service: bool,
    /// The REP 2016 type hash, `RIHS01_…`.
    pub hash: &'static str,
}

impl Interface {
    /// The DDS type name: `package::msg::dds_::Name_` (`srv` for services).
    #[must_use]
    pub fn dds_name(&self) -> String {
        let kind = if self.service { "srv" } else { "msg" };
        format!("{}::{kind}::dds_::{}_", self.name.0, self.name.1)
    }
}

// The hashes of the interfaces reach-ros speaks, as rosidl computes them
// from their definitions (Jazzy and later; the definitions have not
// changed since). tests/py/ros_zenoh_peer.py recomputes each with rosbags.

/// `geometry_msgs/msg/TwistStamped`.
pub const TWIST_STAMPED: Interface = Interface {
    name: crate::msg::TWIST_STAMPED,
    service: false,
    hash: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
};
/// `tf2_msgs/msg/TFMessage`.
pub const TF_MESSAGE: Interface = Interface {
    name: crate::msg::TF_MESSAGE,
    service: false,
    hash: "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
};
/// `diagnostic_msgs/msg/DiagnosticStatus`.
pub const DIAGNOSTIC_STATUS: Interface = Interface {
    name: crate::msg::DIAGNOSTIC_STATUS,
    service: false,
    hash: "RIHS01_b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8a7d2724ed47bf0e4",
};
/// `std_srvs/srv/Trigger`.
pub const TRIGGER: Interface = Interface {
    name: crate::msg::TRIGGER,
    service: true,
    hash: "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f",
};
/// `std_srvs/srv/SetBool`.
pub const SET_BOOL: Interface = Interface {
    name: crate::msg::SET_BOOL,
    service: true,
    hash: "RIHS01_abe9e4bb6b41b40e6789712c00ec8871923e089af3f667a79992a428cff2da0a",
};
/// `moveit_msgs/srv/ServoCommandType`.
pub const SERVO_COMMAND_TYPE: Interface = Interface {
    name: crate::msg::SERVO_COMMAND_TYPE,
    service: true,
    hash: "RIHS01_2065f4daf271249330596d344ecd48f5c2d2a52e3b21b1fc56d99c52b8eeae22",
};

/// The data key of a topic or service: `<domain>/<name>/<type>/<hash>`,
/// the name without its leading and trailing slash.
#[must_use]
pub fn data_key(domain: u16, name: &str, interface: &Interface) -> String {
    format!(
        "{domain}/{}/{}/{}",
        name.trim_matches('/'),
        interface.dds_name(),
        interface.hash
    )
}

/// A part of a liveliness token: each `/` as `%`; an empty part is `%`.
#[must_use]
pub fn mangle(part: &str) -> String {
    if part.is_empty() {
        "%".into()
    } else {
        part.replace('/', "%")
    }
}

/// The QoS of an endpoint as far as reach-ros sets it (liveliness
/// AUTOMATIC, deadline and lifespan infinite).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// RELIABLE (else BEST_EFFORT).
    pub reliable: bool,
    /// TRANSIENT_LOCAL (else VOLATILE).
    pub transient_local: bool,
    /// KEEP_LAST depth (0: the middleware's default, 42).
    pub depth: usize,
}

/// rmw_zenoh's default KEEP_LAST depth (a depth of 0 is taken as it).
pub const DEFAULT_DEPTH: usize = 42;

impl Qos {
    /// The token's QoS part: `<reliability>:<durability>:<history>,<depth>:
    /// <deadline>:<lifespan>:<liveliness>`, each field empty where it is
    /// rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST 42, infinite
    /// durations, AUTOMATIC).
    #[must_use]
    pub fn token_part(&self) -> String {
        let reliability = if self.reliable { "" } else { "2" };
        let durability = if self.transient_local { "1" } else { "" };
        let depth = if self.depth == 0 || self.depth == DEFAULT_DEPTH {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}:{durability}:,{depth}:,:,:,,")
    }
}

/// What a liveliness token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    /// A node (`NN`).
    Node,
    /// A publisher (`MP`).
    Publisher,
    /// A subscription (`MS`).
    Subscription,
    /// A service server (`SS`).
    Service,
    /// A service client (`SC`).
    Client,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            Self::Node => "NN",
            Self::Publisher => "MP",
            Self::Subscription => "MS",
            Self::Service => "SS",
            Self::Client => "SC",
        }
    }
}

/// The node an endpoint belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// The ROS domain.
    pub domain: u16,
    /// The session's Zenoh id, as Zenoh prints it.
    pub zid: String,
    /// The node's id within the session.
    pub node_id: u32,
    /// The security enclave (`/` for none).
    pub enclave: String,
    /// The node's namespace (`/` for none).
    pub namespace: String,
    /// The node's name.
    pub name: String,
}

impl NodeInfo {
    fn prefix(&self, entity_id: u32, kind: EntityKind) -> String {
        let ns = if self.namespace == "/" {
            ""
        } else {
            self.namespace.as_str()
        };
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{entity_id}/{}/{}/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            kind.code(),
            mangle(&self.enclave),
            mangle(ns),
            mangle(&self.name)
        )
    }

    /// The node's own token (its entity id is its node id).
    #[must_use]
    pub fn node_token(&self) -> String {
        self.prefix(self.node_id, EntityKind::Node)
    }

    /// An endpoint's token: `name` is the topic's or service's fully
    /// qualified name.
    #[must_use]
    pub fn endpoint_token(
        &self,
        entity_id: u32,
        kind: EntityKind,
        name: &str,
        interface: &Interface,
        qos: &Qos,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.prefix(entity_id, kind),
            mangle(name),
            mangle(&interface.dds_name()),
            mangle(interface.hash),
            qos.token_part()
        )
    }
}

/// An endpoint's GID: XXH3-128 of its liveliness token, the low 64 bits
/// first, each half little-endian.
#[must_use]
pub fn gid(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128(token.as_bytes()).to_le_bytes()
}

/// The attachment's length.
pub const ATTACHMENT_LEN: usize = 33;

/// The attachment of a sample, query or reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The writer's sequence number (from 1); a reply carries its request's.
    pub sequence: i64,
    /// When it was sent, ns since the Unix epoch.
    pub source_time_ns: i64,
    /// The writer's GID (a reply carries the client's).
    pub gid: [u8; 16],
}

impl Attachment {
    /// The 33 bytes: sequence and time (int64 LE), 16, the GID.
    #[must_use]
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut b = [0u8; ATTACHMENT_LEN];
        b[..8].copy_from_slice(&self.sequence.to_le_bytes());
        b[8..16].copy_from_slice(&self.source_time_ns.to_le_bytes());
        b[16] = 16;
        b[17..].copy_from_slice(&self.gid);
        b
    }

    /// Reads an attachment; what is wrong with it otherwise.
    pub fn decode(b: &[u8]) -> Result<Self, String> {
        if b.len() != ATTACHMENT_LEN {
            return Err(format!(
                "an attachment of {} bytes (rmw_zenoh's has {ATTACHMENT_LEN})",
                b.len()
            ));
        }
        if b[16] != 16 {
            return Err(format!("a GID of length {} (16 expected)", b[16]));
        }
        let int = |r: std::ops::Range<usize>| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[r]);
            i64::from_le_bytes(a)
        };
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&b[17..]);
        Ok(Self {
            sequence: int(0..8),
            source_time_ns: int(8..16),
            gid,
        })
    }
}

/// A CDR payload: the little-endian encapsulation header, then the value.
pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, String> {
    let body =
        cdr_encoding::to_vec::<T, byteorder::LittleEndian>(value).map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Reads a CDR payload in either byte order (header `00 00` big-endian,
/// `00 01` little-endian).
pub fn decode<T: DeserializeOwned>(payload: &[u8]) -> Result<T, String> {
    if payload.len() < 4 {
        return Err(format!(
            "a payload of {} bytes has no CDR header",
            payload.len()
        ));
    }
    let body = &payload[4..];
    let r = match payload[..2] {
        [0, 1] => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        [0, 0] => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        _ => {
            return Err(format!(
                "CDR header {:02x} {:02x} is not plain CDR",
                payload[0], payload[1]
            ));
        }
    };
    r.map(|(v, _)| v).map_err(|e| format!("CDR: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg;

    #[test]
    fn keys_and_tokens_are_rmw_zenohs() {
        assert_eq!(
            data_key(0, "/servo_node/delta_twist_cmds", &TWIST_STAMPED),
            "0/servo_node/delta_twist_cmds/geometry_msgs::msg::dds_::TwistStamped_/\
             RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
        );
        assert_eq!(TRIGGER.dds_name(), "std_srvs::srv::dds_::Trigger_");
        let node = NodeInfo {
            domain: 3,
            zid: "aac3178e146ba6f1fc6e6a4085e77f21".into(),
            node_id: 0,
            enclave: "/".into(),
            namespace: "/".into(),
            name: "reach".into(),
        };
        assert_eq!(
            node.node_token(),
            "@ros2_lv/3/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/reach"
        );
        let q = Qos {
            reliable: true,
            transient_local: true,
            depth: 1,
        };
        assert_eq!(q.token_part(), ":1:,1:,:,:,,");
        let t = node.endpoint_token(4, EntityKind::Subscription, "/tf_static", &TF_MESSAGE, &q);
        assert!(
            t.starts_with(
                "@ros2_lv/3/aac3178e146ba6f1fc6e6a4085e77f21/0/4/MS/%/%/reach/%tf_static/\
                 tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369"
            ),
            "{t}"
        );
        assert!(t.ends_with("/:1:,1:,:,:,,"), "{t}");
        let d = Qos {
            reliable: true,
            transient_local: false,
            depth: 10,
        };
        assert_eq!(d.token_part(), "::,10:,:,:,,");
        assert_eq!(
            Qos {
                reliable: false,
                transient_local: false,
                depth: 42
            }
            .token_part(),
            "2::,:,:,:,,"
        );
        let ns = NodeInfo {
            namespace: "/cell1".into(),
            ..node
        };
        assert!(ns.node_token().ends_with("/NN/%/%cell1/reach"));
    }

    #[test]
    fn an_attachment_reads_back_and_a_bad_one_is_refused() {
        let a = Attachment {
            sequence: 7,
            source_time_ns: 1_700_000_000_123_456_789,
            gid: gid("@ros2_lv/0/1/0/0/NN/%/%/reach"),
        };
        let b = a.encode();
        assert_eq!(b[..8], [7, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(b[16], 16);
        assert_eq!(Attachment::decode(&b), Ok(a));
        assert!(Attachment::decode(&b[..32]).is_err());
        let mut bad = b;
        bad[16] = 8;
        assert!(Attachment::decode(&bad).is_err());
    }

    #[test]
    fn the_gid_is_xxh3_128_low_half_first() {
        // XXH3-128 of the empty input is 99aa06d3014798d86001c324468d497f
        // (the reference implementation's test vector).
        let g = xxhash_rust::xxh3::xxh3_128(b"");
        assert_eq!(g, 0x99aa_06d3_0147_98d8_6001_c324_468d_497f);
        let bytes = gid("");
        assert_eq!(bytes[..8], 0x6001_c324_468d_497f_u64.to_le_bytes());
        assert_eq!(bytes[8..], 0x99aa_06d3_0147_98d8_u64.to_le_bytes());
    }

    #[test]
    fn cdr_payloads_carry_the_header_and_read_back_in_either_order() {
        let t = msg::TriggerResponse {
            success: true,
            message: "ok".into(),
        };
        let p = encode(&t).unwrap();
        // Header, bool, padding to 4, string length 3 (with its NUL), "ok\0".
        assert_eq!(p, [0, 1, 0, 0, 1, 0, 0, 0, 3, 0, 0, 0, b'o', b'k', 0]);
        let back: msg::TriggerResponse = decode(&p).unwrap();
        assert_eq!(back.message, "ok");
        let be = [0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 3, b'o', b'k', 0];
        let back: msg::TriggerResponse = decode(&be).unwrap();
        assert!(back.success && back.message == "ok");
        assert!(decode::<msg::TriggerResponse>(&p[..3]).is_err());
        assert!(decode::<msg::TriggerResponse>(&[0, 7, 0, 0, 1]).is_err());
        assert!(decode::<msg::TriggerResponse>(&p[..9]).is_err());
    }
}
