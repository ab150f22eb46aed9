//! Placeholder being implemented.
use std::path::Path;
use super::{CloudInfo, IoError, PointReader};
use crate::cloud::Cloud;

pub struct XyzReader { info: CloudInfo }
impl XyzReader {
    pub fn open(path: &Path, _columns: Option<&[String]>) -> Result<Self, IoError> { Err(IoError::Unsupported { path: path.into(), what: "xyz (not built yet)".into() }) }
}
impl PointReader for XyzReader {
    fn info(&self) -> &CloudInfo { &self.info }
    fn read_chunk(&mut self, _buf: &mut Cloud, _max: usize) -> Result<usize, IoError> { Ok(0) }
}
