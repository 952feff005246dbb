//! The ROS 2 message definitions harl writes itself (`harl synth --ros2`), as rosbag2
//! embeds them in a `ros2msg` schema: the type's fields, then each type it uses after a
//! line of `=` and `MSG: pkg/Type`. Fields as the ROS 2 interface packages define them
//! (std_msgs, builtin_interfaces, geometry_msgs, sensor_msgs, nav_msgs), comments left
//! out; [`crate::decode::cdr::CdrWriter`] writes the messages.

use crate::decode::cdr::CdrWriter;

const TIME: (&str, &str) = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n");
const HEADER: (&str, &str) = (
    "std_msgs/Header",
    "builtin_interfaces/Time stamp\nstring frame_id\n",
);
const VECTOR3: (&str, &str) = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");
const POINT: (&str, &str) = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n");
const QUATERNION: (&str, &str) = (
    "geometry_msgs/Quaternion",
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
);
const POSE: (&str, &str) = (
    "geometry_msgs/Pose",
    "Point position\nQuaternion orientation\n",
);
const POSE_COV: (&str, &str) = (
    "geometry_msgs/PoseWithCovariance",
    "Pose pose\nfloat64[36] covariance\n",
);
const TWIST: (&str, &str) = ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n");
const TWIST_COV: (&str, &str) = (
    "geometry_msgs/TwistWithCovariance",
    "Twist twist\nfloat64[36] covariance\n",
);
const ROI: (&str, &str) = (
    "sensor_msgs/RegionOfInterest",
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
);

/// A message type: its name and its schema text with every type it uses.
pub struct MsgType {
    /// `pkg/msg/Type`.
    pub name: &'static str,
    fields: &'static str,
    uses: &'static [(&'static str, &'static str)],
}

impl MsgType {
    /// The `ros2msg` schema data.
    pub fn schema(&self) -> String {
        let mut s = self.fields.to_string();
        for (name, fields) in self.uses {
            s.push_str(&"=".repeat(80));
            s.push_str("\nMSG: ");
            s.push_str(name);
            s.push('\n');
            s.push_str(fields);
        }
        s
    }
}

/// sensor_msgs/msg/Image.
pub const IMAGE: MsgType = MsgType {
    name: "sensor_msgs/msg/Image",
    fields: "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    uses: &[HEADER, TIME],
};

/// sensor_msgs/msg/CompressedImage.
pub const COMPRESSED_IMAGE: MsgType = MsgType {
    name: "sensor_msgs/msg/CompressedImage",
    fields: "std_msgs/Header header\nstring format\nuint8[] data\n",
    uses: &[HEADER, TIME],
};

/// sensor_msgs/msg/CameraInfo.
pub const CAMERA_INFO: MsgType = MsgType {
    name: "sensor_msgs/msg/CameraInfo",
    fields: "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
    uses: &[HEADER, TIME, ROI],
};

/// nav_msgs/msg/Odometry.
pub const ODOMETRY: MsgType = MsgType {
    name: "nav_msgs/msg/Odometry",
    fields: "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
    uses: &[
        HEADER, TIME, POSE_COV, POSE, POINT, QUATERNION, TWIST_COV, TWIST, VECTOR3,
    ],
};

/// sensor_msgs/msg/Imu.
pub const IMU: MsgType = MsgType {
    name: "sensor_msgs/msg/Imu",
    fields: "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
    uses: &[HEADER, TIME, QUATERNION, VECTOR3],
};

/// std_msgs/msg/Float64.
pub const FLOAT64: MsgType = MsgType {
    name: "std_msgs/msg/Float64",
    fields: "float64 data\n",
    uses: &[],
};

fn header(w: &mut CdrWriter, t: u64, frame: &str) {
    w.i32((t / 1_000_000_000).min(i32::MAX as u64) as i32)
        .u32((t % 1_000_000_000) as u32)
        .string(frame);
}

/// An Image message.
pub fn image(t: u64, width: u32, height: u32, encoding: &str, step: u32, data: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    header(&mut w, t, "camera");
    w.u32(height)
        .u32(width)
        .string(encoding)
        .u8(0)
        .u32(step)
        .bytes(data);
    w.finish()
}

/// A CompressedImage message.
pub fn compressed_image(t: u64, format: &str, data: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    header(&mut w, t, "camera");
    w.string(format).bytes(data);
    w.finish()
}

/// A CameraInfo of a distortion-free pinhole camera with intrinsics `k`.
pub fn camera_info(t: u64, width: u32, height: u32, k: [f64; 9]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    header(&mut w, t, "camera");
    let p = [
        k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
    ];
    w.u32(height)
        .u32(width)
        .string("plumb_bob")
        .f64_seq(&[0.0; 5])
        .f64_array(&k)
        .f64_array(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
        .f64_array(&p)
        .u32(0)
        .u32(0);
    w.u32(0).u32(0).u32(0).u32(0).bool(false);
    w.finish()
}

/// An Odometry moving forward at `speed` m/s.
pub fn odometry(t: u64, speed: f64) -> Vec<u8> {
    let mut w = CdrWriter::default();
    header(&mut w, t, "odom");
    w.string("base_link")
        .f64_array(&[0.0; 3])
        .f64_array(&[0.0, 0.0, 0.0, 1.0])
        .f64_array(&[0.0; 36])
        .f64_array(&[speed, 0.0, 0.0, 0.0, 0.0, 0.0])
        .f64_array(&[0.0; 36]);
    w.finish()
}

/// An Imu with linear acceleration `a`.
pub fn imu(t: u64, a: [f64; 3]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    header(&mut w, t, "imu");
    w.f64_array(&[0.0, 0.0, 0.0, 1.0])
        .f64_array(&[0.0; 9])
        .f64_array(&[0.0; 3])
        .f64_array(&[0.0; 9])
        .f64_array(&a)
        .f64_array(&[0.0; 9]);
    w.finish()
}

/// A Float64.
pub fn float64(v: f64) -> Vec<u8> {
    let mut w = CdrWriter::default();
    w.f64(v);
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::cdr::{MsgSchema, Value};

    /// Each message reads back by its own schema.
    #[test]
    fn messages_read_back_by_their_definitions() {
        let cases: Vec<(&MsgType, Vec<u8>, &str, Value<'static>)> = vec![
            (
                &IMAGE,
                image(5, 2, 1, "mono8", 2, &[3, 4]),
                "step",
                Value::Number(2.0),
            ),
            (
                &COMPRESSED_IMAGE,
                compressed_image(5, "png", &[1]),
                "format",
                Value::Text(b"png"),
            ),
            (
                &CAMERA_INFO,
                camera_info(
                    5,
                    224,
                    224,
                    [112.0, 0.0, 112.0, 0.0, 110.0, 112.0, 0.0, 0.0, 1.0],
                ),
                "k",
                Value::Numbers(vec![112.0, 0.0, 112.0, 0.0, 110.0, 112.0, 0.0, 0.0, 1.0]),
            ),
            (
                &ODOMETRY,
                odometry(5, 7.5),
                "twist.twist.linear.x",
                Value::Number(7.5),
            ),
            (
                &IMU,
                imu(5, [-1.5, 0.0, 9.8]),
                "linear_acceleration.x",
                Value::Number(-1.5),
            ),
            (&FLOAT64, float64(0.25), "data", Value::Number(0.25)),
        ];
        for (ty, bytes, path, want) in cases {
            let s = MsgSchema::parse(ty.name, &ty.schema()).expect(ty.name);
            let p = s.path(path).expect(path);
            assert_eq!(
                s.read(&bytes, &[&p]).expect(ty.name),
                vec![want],
                "{}",
                ty.name
            );
        }
        let s = MsgSchema::parse(CAMERA_INFO.name, &CAMERA_INFO.schema()).expect("info");
        let roi = s.path("roi").expect("roi");
        assert!(
            s.read(&camera_info(1, 1, 1, [0.0; 9]), &[&roi]).is_ok(),
            "the message is whole"
        );
    }
}
