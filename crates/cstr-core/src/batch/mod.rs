//! Running many pairs, shared by the CLI and the Python wheel: finding the pairs of a folder
//! or list ([`pairs`]), what is written for each pair, in which format ([`outputs`]), and how
//! many pairs run at once, on how many threads each ([`jobs`]).

pub mod colormap;
pub mod jobs;
pub mod outputs;
pub mod pairs;
pub mod pointcloud;

pub use crate::formats::camera::Camera;
pub use jobs::{JobPlan, default_jobs, default_plan, run_in_flight};
pub use outputs::{NAME_PLACEHOLDER, OutputRequest, write_all};
pub use pairs::Pair;

/// Returns early with an [`Error::BadRequest`](crate::Error::BadRequest).
macro_rules! bad_request {
    ($($arg:tt)*) => {
        return Err($crate::Error::BadRequest(format!($($arg)*)))
    };
}
pub(crate) use bad_request;
