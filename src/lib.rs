pub fn _placeholder() {}

pub mod bev;
pub mod dataset;
pub mod eval;
pub mod image;
pub mod pointcloud;
pub mod retrieval;
