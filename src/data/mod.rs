//! Files in and out: Track, Recording, Estimate and Fleet formats (DESIGN.md),
//! validation on read, resampling.

mod error;
mod fleet;
pub mod footprint;
pub mod network;
pub mod outputs;
pub mod plausible;
pub mod raw;
mod recording;
mod recording_file;
pub mod resample;
pub mod table;
mod track_file;
pub mod walk;

pub use error::{parse_name, DataError, UnknownName};
pub use fleet::{fleet_path, line_track_stem, scan_fleet, write_to_fleet, FleetEntry, FleetFilter, FleetScan};
pub use recording::{Recording, RecordingMeta, SensorPosition, Track, Truth};
pub use recording_file::{read_recording, write_recording, Projection, REQUIRED_ACC, TRUTH_COLUMNS};
pub use track_file::{read_track, write_track, TRACK_COLUMNS};
