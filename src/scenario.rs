//! The scenario on the command line: a clap wrapper over
//! `incline_controller::Scenario` (the one scenario enum) and its names.

use incline_controller::Scenario;

/// `--scenario` of `incline sim`, `up`, `montecarlo` and the node processes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ScenarioArg {
    Landing,
    Takeoff,
    /// Approach, hook, stretch, land, motors off, takeoff, tethered hover.
    Full,
}

impl ScenarioArg {
    pub fn scenario(self) -> Scenario {
        match self {
            ScenarioArg::Landing => Scenario::Landing,
            ScenarioArg::Takeoff => Scenario::Takeoff,
            ScenarioArg::Full => Scenario::Full,
        }
    }

    pub fn name(self) -> &'static str {
        name(self.scenario())
    }
}

impl From<ScenarioArg> for Scenario {
    fn from(s: ScenarioArg) -> Scenario {
        s.scenario()
    }
}

/// The scenario's name in reports and on command lines.
pub fn name(s: Scenario) -> &'static str {
    match s {
        Scenario::Landing => "landing",
        Scenario::Takeoff => "takeoff",
        Scenario::Full => "full",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn every_argument_names_its_scenario() {
        for a in ScenarioArg::value_variants() {
            let v = a.to_possible_value().unwrap();
            assert_eq!(v.get_name(), a.name());
        }
    }
}
