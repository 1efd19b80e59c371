pub fn _placeholder() {}

pub mod bev;
pub mod image;
pub mod pointcloud;
