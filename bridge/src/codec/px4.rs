//! PX4's custom flight modes as HEARTBEAT and DO_SET_MODE carry them.

use mavlink::dialects::common::MavModeFlag;

/// PX4 flight modes as carried in HEARTBEAT.custom_mode (main mode in bits 16..24,
/// sub mode in bits 24..32, PX4's `px4_custom_mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Px4Mode {
    Manual,
    Altctl,
    Posctl,
    Acro,
    Offboard,
    Stabilized,
    AutoLoiter,
    AutoLand,
    AutoRtl,
}

impl Px4Mode {
    pub const MAIN_MANUAL: u8 = 1;
    pub const MAIN_ALTCTL: u8 = 2;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_ACRO: u8 = 5;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const MAIN_STABILIZED: u8 = 7;
    pub const SUB_AUTO_LOITER: u8 = 3;
    pub const SUB_AUTO_RTL: u8 = 5;
    pub const SUB_AUTO_LAND: u8 = 6;

    /// (main mode, sub mode).
    pub fn main_sub(self) -> (u8, u8) {
        match self {
            Self::Manual => (Self::MAIN_MANUAL, 0),
            Self::Altctl => (Self::MAIN_ALTCTL, 0),
            Self::Posctl => (Self::MAIN_POSCTL, 0),
            Self::Acro => (Self::MAIN_ACRO, 0),
            Self::Offboard => (Self::MAIN_OFFBOARD, 0),
            Self::Stabilized => (Self::MAIN_STABILIZED, 0),
            Self::AutoLoiter => (Self::MAIN_AUTO, Self::SUB_AUTO_LOITER),
            Self::AutoLand => (Self::MAIN_AUTO, Self::SUB_AUTO_LAND),
            Self::AutoRtl => (Self::MAIN_AUTO, Self::SUB_AUTO_RTL),
        }
    }
    pub fn from_main_sub(main: u8, sub: u8) -> Option<Self> {
        Some(match (main, sub) {
            (Self::MAIN_MANUAL, _) => Self::Manual,
            (Self::MAIN_ALTCTL, _) => Self::Altctl,
            (Self::MAIN_POSCTL, _) => Self::Posctl,
            (Self::MAIN_ACRO, _) => Self::Acro,
            (Self::MAIN_OFFBOARD, _) => Self::Offboard,
            (Self::MAIN_STABILIZED, _) => Self::Stabilized,
            (Self::MAIN_AUTO, Self::SUB_AUTO_LOITER) => Self::AutoLoiter,
            (Self::MAIN_AUTO, Self::SUB_AUTO_LAND) => Self::AutoLand,
            (Self::MAIN_AUTO, Self::SUB_AUTO_RTL) => Self::AutoRtl,
            _ => return None,
        })
    }
    /// HEARTBEAT.custom_mode value (OFFBOARD: 6 << 16 = 393216).
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = self.main_sub();
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }
    pub fn from_custom_mode(custom_mode: u32) -> Option<Self> {
        Self::from_main_sub((custom_mode >> 16) as u8, (custom_mode >> 24) as u8)
    }
    /// The standard base-mode flags PX4 reports with this mode (besides
    /// custom-mode-enabled and armed).
    pub(crate) fn base_flags(self) -> MavModeFlag {
        match self {
            Self::Manual | Self::Acro => MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            Self::Altctl | Self::Posctl | Self::Stabilized => {
                MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                    | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
            }
            Self::Offboard | Self::AutoLoiter | Self::AutoLand | Self::AutoRtl => {
                MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED
                    | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
                    | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
            }
        }
    }
}
