//! Where a run's recorded messages go: [`Sink`].
//! - implemented by the MCAP [`Recorder`](super::Recorder) (JSON channels and the
//!   3D scene channels) and by the live view ([`crate::live::LiveSink`]);
//! - `Option<S>` (nothing when `None`) and `(A, B)` (both) combine them, so
//!   `incline sim` and `incline up` derive each message once for the file and the
//!   live view together.

use incline_live::VehiclePose;
use incline_runtime::msg::ControllerStatus;

use super::mcap::RecordError;
use super::schema::Recordable;

/// A destination of recorded messages.
pub trait Sink {
    /// `msg` on `topic`, received at `log_time_ns` (the run's clock).
    fn put<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError>;

    /// `msg` on its default topic.
    fn record<T: Recordable + Copy + Send + 'static>(
        &mut self,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        self.put(T::TOPIC, log_time_ns, msg)
    }

    /// The vehicle's pose for the 3D scene (tf, pose, tether).
    fn vehicle(&mut self, log_time_ns: u64, v: &VehiclePose) -> Result<(), RecordError>;

    /// The controller's status for the 3D scene (reference trail, phase log).
    fn status(&mut self, log_time_ns: u64, s: &ControllerStatus) -> Result<(), RecordError>;

    /// A metadata record (MCAP only).
    fn metadata(&mut self, _name: &str, _entries: &[(&str, String)]) -> Result<(), RecordError> {
        Ok(())
    }

    /// Ends the output (the MCAP summary and footer).
    fn close(self) -> Result<(), RecordError>
    where
        Self: Sized;
}

impl<S: Sink> Sink for Option<S> {
    fn put<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        self.as_mut()
            .map_or(Ok(()), |s| s.put(topic, log_time_ns, msg))
    }
    fn vehicle(&mut self, log_time_ns: u64, v: &VehiclePose) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.vehicle(log_time_ns, v))
    }
    fn status(&mut self, log_time_ns: u64, st: &ControllerStatus) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.status(log_time_ns, st))
    }
    fn metadata(&mut self, name: &str, entries: &[(&str, String)]) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.metadata(name, entries))
    }
    fn close(self) -> Result<(), RecordError> {
        self.map_or(Ok(()), Sink::close)
    }
}

impl<A: Sink, B: Sink> Sink for (A, B) {
    fn put<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        self.0.put(topic, log_time_ns, msg)?;
        self.1.put(topic, log_time_ns, msg)
    }
    fn vehicle(&mut self, log_time_ns: u64, v: &VehiclePose) -> Result<(), RecordError> {
        self.0.vehicle(log_time_ns, v)?;
        self.1.vehicle(log_time_ns, v)
    }
    fn status(&mut self, log_time_ns: u64, s: &ControllerStatus) -> Result<(), RecordError> {
        self.0.status(log_time_ns, s)?;
        self.1.status(log_time_ns, s)
    }
    fn metadata(&mut self, name: &str, entries: &[(&str, String)]) -> Result<(), RecordError> {
        self.0.metadata(name, entries)?;
        self.1.metadata(name, entries)
    }
    fn close(self) -> Result<(), RecordError> {
        // Both are closed even when the first fails.
        let a = self.0.close();
        let b = self.1.close();
        a.and(b)
    }
}
