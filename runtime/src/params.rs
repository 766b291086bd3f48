//! The one parameter-error type of the workspace and its range checks.
//!
//! - [`ParamError`]: `{key, reason}`; `key` is the field's dotted config path (each
//!   section prefixes its own with [`ParamError::within`]).
//! - [`check_range`], [`check_positive`]: finiteness plus bounds, naming the key.

/// A parameter outside its documented range: `key` is the field's name within its
/// section (the configuration loader prefixes the section).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct ParamError {
    pub key: String,
    pub reason: String,
}

impl ParamError {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }
    /// The same error one level down: `section.key`.
    pub fn within(self, section: &str) -> Self {
        Self {
            key: format!("{section}.{}", self.key),
            reason: self.reason,
        }
    }
}

/// Checks `lo <= v <= hi` (and finiteness) for the field `key`.
pub fn check_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ParamError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ParamError::new(key, format!("{v} is outside [{lo}, {hi}]")))
    }
}

/// Checks `v > 0` (and finiteness) for the field `key`.
pub fn check_positive(key: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ParamError::new(
            key,
            format!("{v} must be a finite number > 0"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_key_and_nest() {
        let e = check_range("mass_kg", 90.0, 0.05, 50.0).unwrap_err();
        assert_eq!(e.key, "mass_kg");
        assert_eq!(
            e.within("vehicle").to_string(),
            "vehicle.mass_kg: 90 is outside [0.05, 50]"
        );
        assert!(check_range("x", f64::NAN, 0.0, 1.0).is_err());
        assert!(check_positive("x", 0.0).is_err());
        assert!(check_positive("x", f64::INFINITY).is_err());
        assert!(check_positive("x", 1e-9).is_ok());
    }
}
