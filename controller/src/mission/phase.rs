//! Names of the mission:
//! - [`Scenario`]: which maneuver (landing, takeoff, full);
//! - [`Phase`]: the phase machine's states and their wire indices.

use serde::{Deserialize, Serialize};

/// Which maneuver to fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    /// From a tethered hover: land, cut the motors.
    Landing,
    /// From landed and tethered: spin up, take off, hover on the tether.
    Takeoff,
    /// The paper's whole maneuver from free flight: approach, hook, stretch, land,
    /// motors off, take off, tethered hover.
    Full,
}

impl Scenario {
    /// Every scenario, in declaration order.
    pub const ALL: [Scenario; 3] = [Scenario::Landing, Scenario::Takeoff, Scenario::Full];

    /// The configuration / command-line name: "landing", "takeoff", "full".
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Landing => "landing",
            Scenario::Takeoff => "takeoff",
            Scenario::Full => "full",
        }
    }

    /// The phase the mission starts in.
    pub fn initial_phase(self) -> Phase {
        match self {
            Scenario::Landing => Phase::Hover,
            Scenario::Takeoff => Phase::MotorsOff,
            Scenario::Full => Phase::Approach,
        }
    }

    /// Whether the vehicle is in the air (rotors at hover speed) when it starts.
    pub fn starts_flying(self) -> bool {
        self != Scenario::Takeoff
    }
}

/// A scenario name that is none of [`Scenario::ALL`]'s.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown scenario `{0}`: expected one of landing, takeoff, full")]
pub struct UnknownScenario(pub String);

impl std::str::FromStr for Scenario {
    type Err = UnknownScenario;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scenario::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| UnknownScenario(s.to_string()))
    }
}

impl std::fmt::Display for Scenario {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Mission phase; the numeric value goes into `MotorCommand::phase`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Phase {
    Hover = 1,
    Land = 2,
    Settle = 3,
    MotorsOff = 4,
    SpinUp = 5,
    Takeoff = 6,
    TetheredHover = 7,
    Abort = 8,
    Approach = 9,
    Hook = 10,
    Stretch = 11,
    /// Free-flight position hold: where an abort goes when the tether is slack.
    FreeHover = 12,
}

impl Phase {
    /// Every phase, in index order.
    pub const ALL: [Phase; 12] = [
        Phase::Hover,
        Phase::Land,
        Phase::Settle,
        Phase::MotorsOff,
        Phase::SpinUp,
        Phase::Takeoff,
        Phase::TetheredHover,
        Phase::Abort,
        Phase::Approach,
        Phase::Hook,
        Phase::Stretch,
        Phase::FreeHover,
    ];

    /// The phase a `MotorCommand::phase` index names.
    pub fn from_index(i: u8) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| *p as u8 == i)
    }

    pub fn name(self) -> &'static str {
        match self {
            Phase::Hover => "hover",
            Phase::Land => "land",
            Phase::Settle => "settle",
            Phase::MotorsOff => "motors_off",
            Phase::SpinUp => "spin_up",
            Phase::Takeoff => "takeoff",
            Phase::TetheredHover => "tethered_hover",
            Phase::Abort => "abort",
            Phase::Approach => "approach",
            Phase::Hook => "hook",
            Phase::Stretch => "stretch",
            Phase::FreeHover => "free_hover",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_phase_round_trips_through_its_wire_index() {
        for p in Phase::ALL {
            assert_eq!(Phase::from_index(p as u8), Some(p), "{}", p.name());
        }
        assert_eq!(Phase::from_index(0), None);
        assert_eq!(Phase::from_index(Phase::ALL.len() as u8 + 1), None);
    }

    #[test]
    fn every_scenario_round_trips_through_its_name() {
        for s in Scenario::ALL {
            assert_eq!(s.name().parse::<Scenario>(), Ok(s));
            assert_eq!(s.to_string(), s.name());
        }
        let e = "land".parse::<Scenario>().unwrap_err().to_string();
        assert!(
            e.contains("`land`") && e.contains("landing, takeoff, full"),
            "{e}"
        );
    }
}
