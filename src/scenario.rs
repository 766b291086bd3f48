//! `--scenario` on every command line: parsed by `incline_controller::Scenario`'s
//! own `FromStr`, its possible values listed from `Scenario::ALL` (the one
//! scenario enum and its names).

use clap::builder::{PossibleValuesParser, TypedValueParser};
use incline_controller::Scenario;

/// The clap parser of `--scenario`.
pub fn parser() -> impl TypedValueParser<Value = Scenario> {
    PossibleValuesParser::new(Scenario::ALL.map(Scenario::name)).try_map(|s| s.parse::<Scenario>())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[arg(long, value_parser = parser(), default_value = "landing")]
        scenario: Scenario,
    }

    #[test]
    fn every_scenario_parses_by_its_name_and_others_are_refused() {
        for s in Scenario::ALL {
            let cli = Cli::try_parse_from(["x", "--scenario", s.name()]).unwrap();
            assert_eq!(cli.scenario, s);
        }
        assert_eq!(
            Cli::try_parse_from(["x"]).unwrap().scenario,
            Scenario::Landing
        );
        let err = Cli::try_parse_from(["x", "--scenario", "hover"])
            .err()
            .unwrap();
        assert!(err.to_string().contains("landing"), "{err}");
    }
}
