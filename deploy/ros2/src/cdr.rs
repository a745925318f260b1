//! The ROS 2 messages the bridge and the `ros2` robot adapter exchange, in the CDR encoding ROS 2 puts on the wire
//! (OMG CDR, little endian, plain — not XCDR2 — with the 4-byte encapsulation header
//! `00 01 00 00`; what `rosidl_typesupport_fastrtps` and rmw_zenoh produce).
//!
//! CDR rules used here: a primitive of size `n` starts at an offset (counted from the end of the
//! encapsulation header) that is a multiple of `n`, the padding bytes are zero; a string is a
//! `uint32` length that counts the terminating NUL, the UTF-8 bytes, then the NUL; a fixed-size
//! array (`float64[36]`) is its elements with no length.
//!
//! ```text
//! geometry_msgs/msg/PoseStamped               geometry_msgs/msg/PoseWithCovarianceStamped
//!   std_msgs/Header header                      std_msgs/Header header
//!     builtin_interfaces/Time stamp               (same)
//!       int32 sec; uint32 nanosec               geometry_msgs/PoseWithCovariance pose
//!     string frame_id                             geometry_msgs/Pose pose
//!   geometry_msgs/Pose pose                       float64[36] covariance
//!     Point position      (float64 x y z)
//!     Quaternion orientation (float64 x y z w)
//! ```

use thiserror::Error;

/// The encapsulation header of little-endian plain CDR (`CDR_LE`).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why a message could not be encoded or decoded.
#[derive(Debug, Error, PartialEq)]
pub enum CdrError {
    #[error("the message ends at byte {at} but {needed} more bytes are needed")]
    Truncated { at: usize, needed: usize },
    #[error("encapsulation header {0:02x?} is not little-endian plain CDR (00 01 00 00)")]
    Encapsulation([u8; 4]),
    #[error("frame_id is not UTF-8 or lacks its terminating NUL")]
    BadString,
    #[error("{trailing} bytes after the end of the message")]
    Trailing { trailing: usize },
    #[error("{field} is not finite")]
    NotFinite { field: &'static str },
    #[error("frame_id contains a NUL byte")]
    NulInString,
    #[error("{field}: a sequence of {len} elements, more than the {max} accepted")]
    TooLong { field: &'static str, len: usize, max: usize },
}

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the UNIX epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Time {
    pub sec: i32,
    /// `0..1_000_000_000`.
    pub nanosec: u32,
}

impl Time {
    /// The time `ns` nanoseconds after the UNIX epoch; `None` past 2038-01-19 (`int32` seconds).
    pub fn from_unix_ns(ns: u64) -> Option<Self> {
        let sec = i32::try_from(ns / 1_000_000_000).ok()?;
        Some(Self { sec, nanosec: (ns % 1_000_000_000) as u32 })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq)]
pub struct RosHeader {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/msg/Pose`: position (m) and unit quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RosPose {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseStamped {
    pub header: RosHeader,
    pub pose: RosPose,
}

/// `geometry_msgs/msg/PoseWithCovarianceStamped`; the covariance is 6×6 row-major in the order
/// `x, y, z, rot-x, rot-y, rot-z` (m², m·rad, rad²).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseWithCovarianceStamped {
    pub header: RosHeader,
    pub pose: RosPose,
    pub covariance: [f64; 36],
}

/// `geometry_msgs/msg/WrenchStamped`: force (N) and torque (N·m), each `[x, y, z]`, in
/// `header.frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct WrenchStamped {
    pub header: RosHeader,
    pub force: [f64; 3],
    pub torque: [f64; 3],
}

/// Appends CDR primitives to a buffer, aligning each to its size.
struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    fn new() -> Self {
        let mut buf = Vec::with_capacity(512);
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let offset = self.buf.len() - CDR_LE_HEADER.len();
        let pad = (n - offset % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    fn header(&mut self, h: &RosHeader) {
        self.i32(h.stamp.sec);
        self.u32(h.stamp.nanosec);
        self.string(&h.frame_id);
    }

    fn pose(&mut self, p: &RosPose) {
        for v in p.position.iter().chain(&p.orientation) {
            self.f64(*v);
        }
    }

    fn bool(&mut self, v: bool) {
        self.buf.push(v as u8);
    }
}

/// Reads CDR primitives back (the inverse of [`CdrWriter`]), for tests and tools.
struct CdrReader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> CdrReader<'a> {
    fn new(bytes: &'a [u8]) -> Result<Self, CdrError> {
        let header: [u8; 4] = bytes
            .get(..4)
            .ok_or(CdrError::Truncated { at: bytes.len(), needed: 4 - bytes.len() })?
            .try_into()
            .expect("4 bytes");
        if header != CDR_LE_HEADER {
            return Err(CdrError::Encapsulation(header));
        }
        Ok(Self { bytes, at: 4 })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let pad = (n - (self.at - 4) % n) % n;
        let start = self.at + pad;
        let end = start + n;
        if end > self.bytes.len() {
            return Err(CdrError::Truncated { at: self.bytes.len(), needed: end - self.bytes.len() });
        }
        self.at = end;
        Ok(&self.bytes[start..end])
    }

    fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    fn string(&mut self) -> Result<String, CdrError> {
        let len = self.u32()? as usize;
        if len == 0 || self.at + len > self.bytes.len() {
            return Err(if len == 0 {
                CdrError::BadString
            } else {
                CdrError::Truncated { at: self.bytes.len(), needed: self.at + len - self.bytes.len() }
            });
        }
        let raw = &self.bytes[self.at..self.at + len];
        self.at += len;
        let (nul, text) = raw.split_last().expect("len ≥ 1");
        if *nul != 0 {
            return Err(CdrError::BadString);
        }
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::BadString)
    }

    fn header(&mut self) -> Result<RosHeader, CdrError> {
        let sec = self.i32()?;
        let nanosec = self.u32()?;
        Ok(RosHeader { stamp: Time { sec, nanosec }, frame_id: self.string()? })
    }

    fn pose(&mut self) -> Result<RosPose, CdrError> {
        let mut v = [0.0; 7];
        for x in v.iter_mut() {
            *x = self.f64()?;
        }
        Ok(RosPose { position: [v[0], v[1], v[2]], orientation: [v[3], v[4], v[5], v[6]] })
    }

    fn finish(self) -> Result<(), CdrError> {
        match self.bytes.len() - self.at {
            0 => Ok(()),
            trailing => Err(CdrError::Trailing { trailing }),
        }
    }

    /// Like [`CdrReader::finish`], but a message that ends off a 4-byte boundary may carry up
    /// to 3 zero bytes of padding (some serialisers pad the whole message).
    fn finish_padded(self) -> Result<(), CdrError> {
        let rest = &self.bytes[self.at..];
        if rest.len() < 4 && rest.iter().all(|b| *b == 0) {
            Ok(())
        } else {
            Err(CdrError::Trailing { trailing: rest.len() })
        }
    }

    fn bool(&mut self) -> Result<bool, CdrError> {
        Ok(self.take(1)?[0] != 0)
    }

    /// A `sequence<float64>` of at most `max` elements.
    fn f64_seq(&mut self, field: &'static str, max: usize) -> Result<Vec<f64>, CdrError> {
        let len = self.u32()? as usize;
        if len > max {
            return Err(CdrError::TooLong { field, len, max });
        }
        (0..len).map(|_| self.f64()).collect()
    }
}

fn check<'a>(
    header: &RosHeader,
    values: impl IntoIterator<Item = &'a f64>,
    field: &'static str,
) -> Result<(), CdrError> {
    if header.frame_id.contains('\0') {
        return Err(CdrError::NulInString);
    }
    if values.into_iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(CdrError::NotFinite { field })
    }
}

impl PoseStamped {
    /// The CDR bytes, encapsulation header included. Fails on non-finite numbers or a NUL in
    /// `frame_id`.
    pub fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        let p = &self.pose;
        check(&self.header, p.position.iter().chain(&p.orientation), "pose")?;
        let mut w = CdrWriter::new();
        w.header(&self.header);
        w.pose(&self.pose);
        Ok(w.buf)
    }

    /// Decodes [`PoseStamped::to_cdr`]'s output (or any ROS 2 publisher's).
    pub fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let msg = Self { header: r.header()?, pose: r.pose()? };
        r.finish()?;
        Ok(msg)
    }
}

impl PoseWithCovarianceStamped {
    /// The CDR bytes, encapsulation header included. Fails on non-finite numbers or a NUL in
    /// `frame_id`.
    pub fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        let p = &self.pose;
        check(&self.header, p.position.iter().chain(&p.orientation), "pose")?;
        check(&self.header, &self.covariance, "covariance")?;
        let mut w = CdrWriter::new();
        w.header(&self.header);
        w.pose(&self.pose);
        for v in &self.covariance {
            w.f64(*v);
        }
        Ok(w.buf)
    }

    /// Decodes [`PoseWithCovarianceStamped::to_cdr`]'s output (or any ROS 2 publisher's).
    pub fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let header = r.header()?;
        let pose = r.pose()?;
        let mut covariance = [0.0; 36];
        for c in covariance.iter_mut() {
            *c = r.f64()?;
        }
        r.finish()?;
        Ok(Self { header, pose, covariance })
    }
}

impl WrenchStamped {
    /// The CDR bytes, encapsulation header included. Fails on non-finite numbers or a NUL in
    /// `frame_id`.
    pub fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        check(&self.header, self.force.iter().chain(&self.torque), "wrench")?;
        let mut w = CdrWriter::new();
        w.header(&self.header);
        for v in self.force.iter().chain(&self.torque) {
            w.f64(*v);
        }
        Ok(w.buf)
    }

    /// Decodes a `WrenchStamped` (any ROS 2 publisher's).
    pub fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let header = r.header()?;
        let mut v = [0.0; 6];
        for x in v.iter_mut() {
            *x = r.f64()?;
        }
        r.finish()?;
        Ok(Self { header, force: [v[0], v[1], v[2]], torque: [v[3], v[4], v[5]] })
    }
}

/// `sensor_msgs/msg/CameraInfo`: the calibration a ROS 2 camera driver publishes beside its
/// images. `k` (3×3), `r` (3×3) and `p` (3×4) are row-major; `d` holds the coefficients of
/// `distortion_model` (`plumb_bob`: k1 k2 p1 p2 k3; `rational_polynomial`: 8).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    pub header: RosHeader,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    /// `x_offset, y_offset, height, width`.
    pub roi: [u32; 4],
    pub do_rectify: bool,
}

/// Most distortion coefficients a `CameraInfo` may carry (OpenCV's largest model has 14).
pub const MAX_DISTORTION_COEFFICIENTS: usize = 64;

impl CameraInfo {
    /// The CDR bytes, encapsulation header included. Fails on non-finite numbers or a NUL in a
    /// string.
    pub fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        check(&self.header, self.d.iter().chain(&self.k).chain(&self.r).chain(&self.p), "camera_info")?;
        if self.distortion_model.contains('\0') {
            return Err(CdrError::NulInString);
        }
        let mut w = CdrWriter::new();
        w.header(&self.header);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.u32(self.d.len() as u32);
        for v in self.d.iter().chain(&self.k).chain(&self.r).chain(&self.p) {
            w.f64(*v);
        }
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        for v in self.roi {
            w.u32(v);
        }
        w.bool(self.do_rectify);
        Ok(w.buf)
    }

    /// Decodes a `CameraInfo` (any ROS 2 publisher's).
    pub fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let header = r.header()?;
        let (height, width) = (r.u32()?, r.u32()?);
        let distortion_model = r.string()?;
        let d = r.f64_seq("d", MAX_DISTORTION_COEFFICIENTS)?;
        let mut arrays = [0.0; 30];
        for v in arrays.iter_mut() {
            *v = r.f64()?;
        }
        let (binning_x, binning_y) = (r.u32()?, r.u32()?);
        let roi = [r.u32()?, r.u32()?, r.u32()?, r.u32()?];
        let do_rectify = r.bool()?;
        r.finish_padded()?;
        Ok(Self {
            header,
            height,
            width,
            distortion_model,
            d,
            k: arrays[..9].try_into().expect("9"),
            r: arrays[9..18].try_into().expect("9"),
            p: arrays[18..].try_into().expect("12"),
            binning_x,
            binning_y,
            roi,
            do_rectify,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unhex(s: &str) -> Vec<u8> {
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    fn pose() -> RosPose {
        RosPose { position: [0.5, -0.25, 1.0], orientation: [0.0, 0.0, 0.0, 1.0] }
    }

    // The byte vectors below were produced by an independent implementation, the `rosbags`
    // Python package (0.11.9, its ROS 2 Jazzy type store), not by this code:
    //
    //   from rosbags.typesys import Stores, get_typestore
    //   ts = get_typestore(Stores.ROS2_JAZZY); T = ts.types
    //   h = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
    //           sec=1765636800, nanosec=123456789), frame_id='map')
    //   pose = T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=0.5, y=-0.25, z=1.0),
    //           orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0))
    //   ts.serialize_cdr(T['geometry_msgs/msg/PoseStamped'](header=h, pose=pose),
    //                    'geometry_msgs/msg/PoseStamped').hex()
    const POSE_STAMPED_HEX: &str = "00010000c07a3d6915cd5b07040000006d617000000000000000e03f000000000000d0bf\
        000000000000f03f000000000000000000000000000000000000000000000000000000000000f03f";

    //   cov = numpy.zeros(36); cov[[0, 7, 14, 21, 28, 35]] = [1e-4, 4e-4, 9e-4, 0.01, 0.04, 0.09]
    //   cov[1] = cov[6] = 2e-5
    //   ts.serialize_cdr(T['geometry_msgs/msg/PoseWithCovarianceStamped'](
    //       header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=7, nanosec=8),
    //                                       frame_id='camera_optical'),
    //       pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=cov)),
    //       'geometry_msgs/msg/PoseWithCovarianceStamped').hex()
    const POSE_WITH_COVARIANCE_STAMPED_HEX: &str =
        "0001000007000000080000000f00000063616d6572615f6f70746963616c000000000000000000000000e03f00000000\
        0000d0bf000000000000f03f000000000000000000000000000000000000000000000000000000000000f03f2d431ceb\
        e2361a3ff168e388b5f8f43e0000000000000000000000000000000000000000000000000000000000000000f168e388\
        b5f8f43e2d431cebe2363a3f000000000000000000000000000000000000000000000000000000000000000000000000\
        00000000000000000000000092cb7f48bf7d4d3f00000000000000000000000000000000000000000000000000000000\
        00000000000000000000000000000000000000007b14ae47e17a843f0000000000000000000000000000000000000000\
        000000000000000000000000000000000000000000000000000000007b14ae47e17aa43f000000000000000000000000\
        0000000000000000000000000000000000000000000000000000000000000000000000000ad7a3703d0ab73f";

    //   V = T['geometry_msgs/msg/Vector3']
    //   h = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
    //           sec=1765636800, nanosec=123456789), frame_id='tool0')
    //   ts.serialize_cdr(T['geometry_msgs/msg/WrenchStamped'](header=h, wrench=T['geometry_msgs/msg/Wrench'](
    //       force=V(x=1.5, y=-2.0, z=10.25), torque=V(x=0.125, y=-0.5, z=0.0))),
    //       'geometry_msgs/msg/WrenchStamped').hex()
    const WRENCH_STAMPED_HEX: &str =
        "00010000c07a3d6915cd5b0706000000746f6f6c3000000000000000000000000000f83f\
        00000000000000c00000000000802440000000000000c03f000000000000e0bf0000000000000000";

    #[test]
    fn wrench_stamped_matches_the_reference_bytes_and_decodes_back() {
        let msg = WrenchStamped {
            header: RosHeader {
                stamp: Time::from_unix_ns(1_765_636_800_123_456_789).unwrap(),
                frame_id: "tool0".into(),
            },
            force: [1.5, -2.0, 10.25],
            torque: [0.125, -0.5, 0.0],
        };
        let bytes = msg.to_cdr().unwrap();
        assert_eq!(bytes, unhex(WRENCH_STAMPED_HEX));
        assert_eq!(WrenchStamped::from_cdr(&bytes).unwrap(), msg);
        let mut bad = msg.clone();
        bad.torque[2] = f64::INFINITY;
        assert!(bad.to_cdr().unwrap_err().to_string().contains("wrench"));
        assert!(WrenchStamped::from_cdr(&bytes[..bytes.len() - 3]).is_err());
    }

    //   h = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=7, nanosec=8),
    //                                 frame_id='cam0_optical')
    //   m = T['sensor_msgs/msg/CameraInfo'](header=h, height=480, width=640, distortion_model='plumb_bob',
    //       d=numpy.array([-0.28, 0.07, 0.001, -0.0005, 0.0]),
    //       k=numpy.array([535.9, 0, 342.3, 0, 535.9, 235.6, 0, 0, 1.0]), r=numpy.eye(3).ravel(),
    //       p=numpy.array([535.9, 0, 342.3, 0, 0, 535.9, 235.6, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
    //       roi=T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    //   ts.serialize_cdr(m, 'sensor_msgs/msg/CameraInfo').hex()
    const CAMERA_INFO_HEX: &str = "0001000007000000080000000d00000063616d305f6f70746963616c00000000e0010000800200000a000000\
        706c756d625f626f6200000005000000ec51b81e85ebd1bfec51b81e85ebb13ffca9f1d24d62503ffca9f1d24d6240bf0000000000000000\
        3333333333bf80400000000000000000cdcccccccc64754000000000000000003333333333bf80403333333333736d400000000000000000\
        0000000000000000000000000000f03f000000000000f03f00000000000000000000000000000000000000000000000000000000\
        0000f03f000000000000000000000000000000000000000000000000000000000000f03f3333333333bf80400000000000000000cdcc\
        cccccc647540000000000000000000000000000000003333333333bf80403333333333736d400000000000000000000000000000000000\
        00000000000000000000000000f03f000000000000000000000000000000000000000000000000000000000000000000";

    #[test]
    fn camera_info_matches_the_reference_bytes_and_decodes_back() {
        let msg = CameraInfo {
            header: RosHeader { stamp: Time { sec: 7, nanosec: 8 }, frame_id: "cam0_optical".into() },
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.28, 0.07, 0.001, -0.0005, 0.0],
            k: [535.9, 0.0, 342.3, 0.0, 535.9, 235.6, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [535.9, 0.0, 342.3, 0.0, 0.0, 535.9, 235.6, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: [0; 4],
            do_rectify: false,
        };
        let bytes = msg.to_cdr().unwrap();
        assert_eq!(bytes, unhex(CAMERA_INFO_HEX));
        assert_eq!(CameraInfo::from_cdr(&bytes).unwrap(), msg);
        // Padding to a 4-byte boundary is accepted, anything else after the end is not.
        let mut padded = bytes.clone();
        padded.extend([0, 0, 0]);
        assert_eq!(CameraInfo::from_cdr(&padded).unwrap(), msg);
        padded.push(0);
        assert!(CameraInfo::from_cdr(&padded).is_err());
        // A distortion sequence claiming a huge length is refused before anything is read.
        let mut long = bytes.clone();
        let at = 4 + 4 + 4 + 4 + 13 + 3 + 4 + 4 + 4 + 10 + 2; // through the model string's padding
        long[at..at + 4].copy_from_slice(&1_000_000u32.to_le_bytes());
        assert!(
            matches!(CameraInfo::from_cdr(&long), Err(CdrError::TooLong { field: "d", .. })),
            "{:?}",
            CameraInfo::from_cdr(&long)
        );
    }

    fn covariance() -> [f64; 36] {
        let mut c = [0.0; 36];
        for (i, v) in [1e-4, 4e-4, 9e-4, 0.01, 0.04, 0.09].into_iter().enumerate() {
            c[i * 7] = v;
        }
        c[1] = 2e-5;
        c[6] = 2e-5;
        c
    }

    #[test]
    fn pose_stamped_matches_the_reference_bytes_and_decodes_back() {
        let msg = PoseStamped {
            header: RosHeader {
                stamp: Time::from_unix_ns(1_765_636_800_123_456_789).unwrap(),
                frame_id: "map".into(),
            },
            pose: pose(),
        };
        let bytes = msg.to_cdr().unwrap();
        assert_eq!(bytes, unhex(POSE_STAMPED_HEX));
        assert_eq!(bytes.len(), 76);
        assert_eq!(PoseStamped::from_cdr(&bytes).unwrap(), msg);
    }

    #[test]
    fn pose_with_covariance_stamped_matches_the_reference_bytes_and_decodes_back() {
        let msg = PoseWithCovarianceStamped {
            header: RosHeader { stamp: Time { sec: 7, nanosec: 8 }, frame_id: "camera_optical".into() },
            pose: pose(),
            covariance: covariance(),
        };
        let bytes = msg.to_cdr().unwrap();
        // "camera_optical" + NUL ends at data offset 27: five zero bytes align the first float64.
        assert_eq!(bytes, unhex(POSE_WITH_COVARIANCE_STAMPED_HEX));
        assert_eq!(bytes.len(), 380);
        assert_eq!(PoseWithCovarianceStamped::from_cdr(&bytes).unwrap(), msg);
    }

    #[test]
    fn an_empty_frame_id_is_a_one_byte_string_and_needs_no_padding() {
        let msg = PoseStamped {
            header: RosHeader { stamp: Time { sec: 0, nanosec: 0 }, frame_id: String::new() },
            pose: pose(),
        };
        let bytes = msg.to_cdr().unwrap();
        // sec, nanosec, len = 1, NUL, then 3 bytes of padding to the float64 at offset 16.
        assert_eq!(&bytes[4..20], &[0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(bytes.len(), 4 + 16 + 56);
        assert_eq!(PoseStamped::from_cdr(&bytes).unwrap(), msg);
    }

    #[test]
    fn bad_messages_are_refused_with_the_reason() {
        let good = PoseStamped {
            header: RosHeader { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "map".into() },
            pose: pose(),
        };
        let mut nan = good.clone();
        nan.pose.position[1] = f64::NAN;
        assert_eq!(nan.to_cdr(), Err(CdrError::NotFinite { field: "pose" }));
        let mut nul = good.clone();
        nul.header.frame_id = "ma\0p".into();
        assert_eq!(nul.to_cdr(), Err(CdrError::NulInString));

        let bytes = good.to_cdr().unwrap();
        assert!(matches!(PoseStamped::from_cdr(&bytes[..40]), Err(CdrError::Truncated { .. })));
        let mut big_endian = bytes.clone();
        big_endian[1] = 0x00;
        assert_eq!(PoseStamped::from_cdr(&big_endian), Err(CdrError::Encapsulation([0, 0, 0, 0])));
        let mut longer = bytes.clone();
        longer.extend_from_slice(&[0; 3]);
        assert_eq!(PoseStamped::from_cdr(&longer), Err(CdrError::Trailing { trailing: 3 }));
        let mut no_nul = bytes;
        no_nul[16 + 3] = b'x';
        assert_eq!(PoseStamped::from_cdr(&no_nul), Err(CdrError::BadString));
    }

    #[test]
    fn stamps_split_into_seconds_and_nanoseconds_and_2038_is_refused() {
        assert_eq!(Time::from_unix_ns(1_500_000_001), Some(Time { sec: 1, nanosec: 500_000_001 }));
        assert_eq!(Time::from_unix_ns((i32::MAX as u64 + 1) * 1_000_000_000), None);
    }
}
