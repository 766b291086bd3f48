//! The `[mocap]` config section (client side) and the mocap server's settings
//! (emulator side).
//!
//! - `source`: `natnet://HOST[:PORT]` (PORT = Motive's command port, default 1510;
//!   unicast or multicast is what the server's SERVERINFO says) or
//!   `qtm://HOST[:PORT]` (Qualisys RT over TCP, default 22223, little endian).
//! - `rigid_body_id`: the streamed id (NatNet) or the 1-based body index (QTM).
//! - `up_axis`, `world_rpy_deg`, `mocap_origin_world_m`, `rigid_body_from_body_rpy_deg`:
//!   the frame conversion ([`crate::frame::FrameMap`]).
//! - `gate`: the pose-quality gate ([`crate::gate::GateParams`]).
//! - [`MocapConfig::validate`] names the offending key (`mocap.…` once the loader
//!   prefixes the section).

use std::net::{Ipv4Addr, SocketAddr, ToSocketAddrs};

use incline_runtime::model::ParamError;
use serde::{Deserialize, Serialize};

use crate::frame::{FrameMap, UpAxis};
use crate::gate::GateParams;
use crate::natnet::DEFAULT_COMMAND_PORT;

pub const DEFAULT_QTM_PORT: u16 = 22223;

/// The mocap system's protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    NatNet,
    Qualisys,
}

/// A parsed `mocap.source` URL.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Source {
    pub protocol: Protocol,
    pub host: String,
    pub port: u16,
}

impl Source {
    pub fn parse(url: &str) -> Result<Self, String> {
        let (scheme, rest) = url
            .split_once("://")
            .ok_or_else(|| format!("{url:?} is not SCHEME://HOST[:PORT] (natnet:// or qtm://)"))?;
        let (protocol, default_port) = match scheme {
            "natnet" => (Protocol::NatNet, DEFAULT_COMMAND_PORT),
            "qtm" => (Protocol::Qualisys, DEFAULT_QTM_PORT),
            other => return Err(format!("unknown scheme {other:?} (natnet:// or qtm://)")),
        };
        if rest.is_empty() || rest.contains('/') || rest.contains('?') {
            return Err(format!(
                "{url:?}: expected only HOST[:PORT] after {scheme}://"
            ));
        }
        let (host, port) = match rest.rsplit_once(':') {
            Some((h, p)) => (
                h,
                p.parse::<u16>()
                    .ok()
                    .filter(|&p| p != 0)
                    .ok_or_else(|| format!("{url:?}: port {p:?} is not in 1..=65535"))?,
            ),
            None => (rest, default_port),
        };
        if host.is_empty() {
            return Err(format!("{url:?}: empty host"));
        }
        Ok(Self {
            protocol,
            host: host.to_string(),
            port,
        })
    }

    /// Resolves HOST:PORT to an IPv4 socket address.
    pub fn resolve(&self) -> std::io::Result<SocketAddr> {
        (self.host.as_str(), self.port)
            .to_socket_addrs()?
            .find(|a| a.is_ipv4())
            .ok_or_else(|| {
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("{}: no IPv4 address", self.host),
                )
            })
    }
}

/// `[mocap]`: where the poses come from and how to read them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocapConfig {
    /// `natnet://HOST[:PORT]` or `qtm://HOST[:PORT]`.
    pub source: String,
    /// The vehicle's rigid body: NatNet streaming id, or QTM 6DOF body number (1-based).
    pub rigid_body_id: i32,
    /// The mocap's up axis: "y" (Motive default) or "z".
    pub up_axis: UpAxis,
    /// Extra fixed rotation from the up-converted mocap world to ours: roll, pitch,
    /// yaw, deg (z-y-x); each in [-360, 360].
    pub world_rpy_deg: [f64; 3],
    /// Where the mocap origin sits in our world, m; each within ±1000.
    pub mocap_origin_world_m: [f64; 3],
    /// rigid_body_from_body as roll, pitch, yaw (deg); absent: the rigid body was
    /// defined aligned with the mocap axes on the level vehicle facing world +x.
    pub rigid_body_from_body_rpy_deg: Option<[f64; 3]>,
    /// Local interface for multicast membership (NatNet), e.g. "0.0.0.0".
    pub multicast_interface: Ipv4Addr,
    /// How long to wait for the server's answer to connect, s; (0, 60].
    pub connect_timeout_s: f64,
    /// Keep-alive period to a unicast NatNet server, s; (0, 60].
    pub keepalive_s: f64,
    pub gate: GateParams,
}

impl Default for MocapConfig {
    fn default() -> Self {
        Self {
            source: format!("natnet://127.0.0.1:{DEFAULT_COMMAND_PORT}"),
            rigid_body_id: 1,
            up_axis: UpAxis::Y,
            world_rpy_deg: [0.0; 3],
            mocap_origin_world_m: [0.0; 3],
            rigid_body_from_body_rpy_deg: None,
            multicast_interface: Ipv4Addr::UNSPECIFIED,
            connect_timeout_s: 2.0,
            keepalive_s: 1.0,
            gate: GateParams::default(),
        }
    }
}

impl MocapConfig {
    pub fn source(&self) -> Result<Source, ParamError> {
        Source::parse(&self.source).map_err(|r| ParamError::new("source", r))
    }

    pub fn frame_map(&self) -> FrameMap {
        FrameMap::new(
            self.up_axis,
            self.world_rpy_deg,
            self.mocap_origin_world_m,
            self.rigid_body_from_body_rpy_deg,
        )
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        use incline_runtime::model::check_range;
        self.source()?;
        if self.rigid_body_id < 0 {
            return Err(ParamError::new(
                "rigid_body_id",
                format!("{} must be >= 0", self.rigid_body_id),
            ));
        }
        for (i, v) in self.world_rpy_deg.iter().enumerate() {
            check_range(&format!("world_rpy_deg[{i}]"), *v, -360.0, 360.0)?;
        }
        for (i, v) in self.mocap_origin_world_m.iter().enumerate() {
            check_range(&format!("mocap_origin_world_m[{i}]"), *v, -1000.0, 1000.0)?;
        }
        if let Some(rpy) = self.rigid_body_from_body_rpy_deg {
            for (i, v) in rpy.iter().enumerate() {
                check_range(
                    &format!("rigid_body_from_body_rpy_deg[{i}]"),
                    *v,
                    -360.0,
                    360.0,
                )?;
            }
        }
        check_range("connect_timeout_s", self.connect_timeout_s, 1e-3, 60.0)?;
        check_range("keepalive_s", self.keepalive_s, 1e-3, 60.0)?;
        self.gate
            .validate()
            .map_err(|e| ParamError::new(format!("gate.{}", e.key), e.reason))
    }
}

/// The emulator's mocap server (`emulate.mocap_url` picks the protocol and port).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// NatNet command port (the data port is `data_port`).
    pub command_port: u16,
    pub data_port: u16,
    /// Multicast group for frames; absent: unicast to every client that connected
    /// (and keeps alive within `client_timeout_s`).
    pub multicast_group: Option<Ipv4Addr>,
    /// Interface the multicast frames leave by (0.0.0.0: the routing table's).
    pub multicast_interface: Ipv4Addr,
    /// NatNet bitstream version served, "3.1", "4.0" or "4.1".
    pub natnet_version: String,
    /// Frame rate, Hz; [1, 1000].
    pub rate_hz: f64,
    /// A unicast client that sent nothing for this long is dropped, s; (0, 3600].
    pub client_timeout_s: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            command_port: DEFAULT_COMMAND_PORT,
            data_port: crate::natnet::DEFAULT_DATA_PORT,
            multicast_group: None,
            multicast_interface: Ipv4Addr::UNSPECIFIED,
            natnet_version: "4.1".into(),
            rate_hz: 120.0,
            client_timeout_s: 10.0,
        }
    }
}

impl ServerConfig {
    pub fn version(&self) -> Result<crate::natnet::Version, ParamError> {
        use crate::natnet::Version;
        match self.natnet_version.as_str() {
            "3.0" => Ok(Version::V3_0),
            "3.1" => Ok(Version::V3_1),
            "4.0" => Ok(Version::V4_0),
            "4.1" => Ok(Version::V4_1),
            other => Err(ParamError::new(
                "natnet_version",
                format!("{other:?} is not one of \"3.0\", \"3.1\", \"4.0\", \"4.1\""),
            )),
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        use incline_runtime::model::check_range;
        self.version()?;
        check_range("rate_hz", self.rate_hz, 1.0, 1000.0)?;
        check_range("client_timeout_s", self.client_timeout_s, 1e-3, 3600.0)?;
        if let Some(g) = self.multicast_group {
            if !g.is_multicast() {
                return Err(ParamError::new(
                    "multicast_group",
                    format!("{g} is not a multicast address"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_with_default_ports() {
        let s = Source::parse("natnet://10.0.0.5").unwrap();
        assert_eq!(
            (s.protocol, s.host.as_str(), s.port),
            (Protocol::NatNet, "10.0.0.5", 1510)
        );
        let s = Source::parse("natnet://localhost:3000").unwrap();
        assert_eq!(s.port, 3000);
        let s = Source::parse("qtm://qtm-pc").unwrap();
        assert_eq!((s.protocol, s.port), (Protocol::Qualisys, 22223));
        for bad in [
            "vrpn://x",
            "natnet://",
            "natnet://h:0",
            "natnet://h:99999",
            "h:1510",
            "natnet://h:1/x",
        ] {
            assert!(Source::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn config_reads_from_toml_and_rejects_unknown_keys() {
        let c: MocapConfig = toml::from_str(
            r#"
            source = "natnet://192.168.1.10:1510"
            rigid_body_id = 3
            up_axis = "z"
            [gate]
            timeout_s = 0.05
            "#,
        )
        .unwrap();
        assert_eq!(c.rigid_body_id, 3);
        assert_eq!(c.up_axis, UpAxis::Z);
        assert_eq!(c.gate.timeout_s, 0.05);
        c.validate().unwrap();
        assert!(toml::from_str::<MocapConfig>("up_axis = \"x\"").is_err());
        assert!(toml::from_str::<MocapConfig>("rigid_bodyid = 1").is_err());
        assert!(toml::from_str::<MocapConfig>("[gate]\ntimeout = 1").is_err());
    }

    #[test]
    fn validate_names_the_key() {
        let c = MocapConfig {
            source: "tcp://x".into(),
            ..MocapConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().key, "source");
        let mut c = MocapConfig::default();
        c.gate.timeout_s = 0.0;
        assert_eq!(c.validate().unwrap_err().key, "gate.timeout_s");
        let mut c = MocapConfig::default();
        c.world_rpy_deg[2] = f64::NAN;
        assert_eq!(c.validate().unwrap_err().key, "world_rpy_deg[2]");
        let s = ServerConfig {
            natnet_version: "2.9".into(),
            ..ServerConfig::default()
        };
        assert_eq!(s.validate().unwrap_err().key, "natnet_version");
        let s = ServerConfig {
            multicast_group: Some(Ipv4Addr::new(10, 0, 0, 1)),
            ..ServerConfig::default()
        };
        assert_eq!(s.validate().unwrap_err().key, "multicast_group");
        ServerConfig::default().validate().unwrap();
    }
}
