//! Mxt packet codec: the 196-byte `MXTCMD` struct (docs/reference/melfa.md §2), pure, no I/O.
//!
//! Owns: the byte layout (little-endian, natural C alignment with explicit reserve words), the
//! typed command/type/IO codes, the 40-byte union views, and the only mm/f32 ↔ SI conversions of
//! the crate. Must never: touch a socket, allocate, panic on input, or accept a datagram whose
//! length is not exactly [`PACKET_LEN`].
//!
//! The same struct is used in both directions; fields that only have a meaning in one direction
//! (`TCount`, `RecvType1..3` as commands, `BitMask` in replies) are still carried so that the
//! simulator and the driver share one codec.

use thiserror::Error;

/// Size of an Mxt datagram in either direction.
pub const PACKET_LEN: usize = 196;

/// Byte offsets of every field (melfa.md §2.1, checked with gcc against the MEAP/TORK headers).
pub mod offset {
    /// `Command` (u16).
    pub const COMMAND: usize = 0;
    /// `SendType` (u16).
    pub const SEND_TYPE: usize = 2;
    /// `RecvType` (u16).
    pub const RECV_TYPE: usize = 4;
    /// `reserve` (u16, zero).
    pub const RESERVE0: usize = 6;
    /// `dat` (40-byte union).
    pub const DAT0: usize = 8;
    /// `SendIOType` (u16).
    pub const SEND_IO_TYPE: usize = 48;
    /// `RecvIOType` (u16).
    pub const RECV_IO_TYPE: usize = 50;
    /// `BitTop` (u16).
    pub const BIT_TOP: usize = 52;
    /// `BitMask` (u16).
    pub const BIT_MASK: usize = 54;
    /// `IoData` (u16).
    pub const IO_DATA: usize = 56;
    /// `TCount` (u16).
    pub const T_COUNT: usize = 58;
    /// `CCount` (u32).
    pub const C_COUNT: usize = 60;
    /// `RecvType1` (u16).
    pub const RECV_TYPE1: usize = 64;
    /// `reserve1`.
    pub const RESERVE1: usize = 66;
    /// `dat1`.
    pub const DAT1: usize = 68;
    /// `RecvType2` (u16).
    pub const RECV_TYPE2: usize = 108;
    /// `reserve2`.
    pub const RESERVE2: usize = 110;
    /// `dat2`.
    pub const DAT2: usize = 112;
    /// `RecvType3` (u16).
    pub const RECV_TYPE3: usize = 152;
    /// `reserve3`.
    pub const RESERVE3: usize = 154;
    /// `dat3`.
    pub const DAT3: usize = 156;
}

/// Size of one union payload.
pub const PAYLOAD_LEN: usize = 40;

/// `Command` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    /// 0: real-time external command invalid — no motion, monitor slots are still filled.
    Null,
    /// 1: the command in `dat` is valid.
    Move,
    /// 255: ends Mxt on the controller.
    End,
}

impl Command {
    /// Wire code.
    pub const fn code(self) -> u16 {
        match self {
            Command::Null => 0,
            Command::Move => 1,
            Command::End => 255,
        }
    }

    /// Parse a wire code.
    pub const fn from_code(code: u16) -> Option<Self> {
        match code {
            0 => Some(Command::Null),
            1 => Some(Command::Move),
            255 => Some(Command::End),
            _ => None,
        }
    }
}

/// `SendType` / `RecvType*` data type codes 0–11 (melfa.md §2.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataType {
    /// 0: no data.
    Null,
    /// 1: XYZ command value.
    Pose,
    /// 2: joint command value.
    Joint,
    /// 3: motor pulse command value.
    Pulse,
    /// 4: XYZ after the Mxt filter.
    FPose,
    /// 5: joint after the Mxt filter.
    FJoint,
    /// 6: pulse after the Mxt filter.
    FPulse,
    /// 7: XYZ from encoder feedback.
    FbPose,
    /// 8: joint from encoder feedback.
    FbJoint,
    /// 9: pulse from encoder feedback.
    FbPulse,
    /// 10: current command [%] (integer view).
    CmdCur,
    /// 11: current feedback [%] (integer view).
    FbkCur,
}

/// Which union view a [`DataType`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// No data.
    None,
    /// [`PoseMm`].
    Pose,
    /// 8 × f32 joints.
    Joint,
    /// 8 × i32 pulses.
    Pulse,
    /// 8 × i32 integers (currents).
    Integer,
}

impl DataType {
    /// All codes in wire order.
    pub const ALL: [DataType; 12] = [
        DataType::Null,
        DataType::Pose,
        DataType::Joint,
        DataType::Pulse,
        DataType::FPose,
        DataType::FJoint,
        DataType::FPulse,
        DataType::FbPose,
        DataType::FbJoint,
        DataType::FbPulse,
        DataType::CmdCur,
        DataType::FbkCur,
    ];

    /// Wire code.
    pub const fn code(self) -> u16 {
        match self {
            DataType::Null => 0,
            DataType::Pose => 1,
            DataType::Joint => 2,
            DataType::Pulse => 3,
            DataType::FPose => 4,
            DataType::FJoint => 5,
            DataType::FPulse => 6,
            DataType::FbPose => 7,
            DataType::FbJoint => 8,
            DataType::FbPulse => 9,
            DataType::CmdCur => 10,
            DataType::FbkCur => 11,
        }
    }

    /// Parse a wire code.
    pub const fn from_code(code: u16) -> Option<Self> {
        if (code as usize) < Self::ALL.len() {
            Some(Self::ALL[code as usize])
        } else {
            None
        }
    }

    /// The union view this type is read through.
    pub const fn view(self) -> View {
        match self {
            DataType::Null => View::None,
            DataType::Pose | DataType::FPose | DataType::FbPose => View::Pose,
            DataType::Joint | DataType::FJoint | DataType::FbJoint => View::Joint,
            DataType::Pulse | DataType::FPulse | DataType::FbPulse => View::Pulse,
            DataType::CmdCur | DataType::FbkCur => View::Integer,
        }
    }

    /// Whether the type is allowed as a command (`SendType` with `Command = MOVE`).
    pub const fn is_command(self) -> bool {
        matches!(self, DataType::Pose | DataType::Joint | DataType::Pulse)
    }
}

/// `SendIOType` / `RecvIOType` codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum IoType {
    /// 0: none.
    Null,
    /// 1: output signals.
    Out,
    /// 2: input signals.
    In,
}

impl IoType {
    /// Wire code.
    pub const fn code(self) -> u16 {
        match self {
            IoType::Null => 0,
            IoType::Out => 1,
            IoType::In => 2,
        }
    }

    /// Parse a wire code.
    pub const fn from_code(code: u16) -> Option<Self> {
        match code {
            0 => Some(IoType::Null),
            1 => Some(IoType::Out),
            2 => Some(IoType::In),
            _ => None,
        }
    }
}

/// The POSE view of a union, in wire units: mm for XYZ, rad for ABC.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseMm {
    /// x, y, z in mm.
    pub xyz_mm: [f32; 3],
    /// a, b, c in rad; the rotation is Rz(c)·Ry(b)·Rx(a) (fixed-axis X-Y-Z).
    pub abc_rad: [f32; 3],
    /// l1, l2: additional axes (mm or rad).
    pub l: [f32; 2],
    /// Structural flag 1 (bit meanings unconfirmed, melfa.md §9).
    pub sflg1: u32,
    /// Structural flag 2.
    pub sflg2: u32,
}

/// A pose in SI units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseSi {
    /// Position in m (base frame).
    pub p_m: [f64; 3],
    /// Fixed-axis X-Y-Z angles a, b, c in rad: R = Rz(c)·Ry(b)·Rx(a).
    pub abc_rad: [f64; 3],
}

impl PoseMm {
    /// Convert to SI (mm → m). Additional axes and flags are dropped.
    pub fn to_si(&self) -> PoseSi {
        PoseSi {
            p_m: self.xyz_mm.map(|v| f64::from(v) * 1e-3),
            abc_rad: self.abc_rad.map(f64::from),
        }
    }

    /// Build from SI (m → mm), additional axes zero and flags given.
    pub fn from_si(pose: &PoseSi, sflg1: u32, sflg2: u32) -> Self {
        PoseMm {
            xyz_mm: pose.p_m.map(|v| (v * 1e3) as f32),
            abc_rad: pose.abc_rad.map(|v| v as f32),
            l: [0.0; 2],
            sflg1,
            sflg2,
        }
    }
}

/// One 40-byte union (`dat`, `dat1`, `dat2`, `dat3`), stored as its raw little-endian bytes and
/// read or written through the POSE / JOINT / PULSE / integer views, like the C union.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Payload(pub [u8; PAYLOAD_LEN]);

impl Default for Payload {
    fn default() -> Self {
        Payload([0; PAYLOAD_LEN])
    }
}

impl Payload {
    /// All-zero payload.
    pub const ZERO: Payload = Payload([0; PAYLOAD_LEN]);

    fn word(&self, i: usize) -> [u8; 4] {
        let mut w = [0u8; 4];
        w.copy_from_slice(&self.0[4 * i..4 * i + 4]);
        w
    }

    fn set_word(&mut self, i: usize, w: [u8; 4]) {
        self.0[4 * i..4 * i + 4].copy_from_slice(&w);
    }

    /// JOINT view: j1..j8 as f32 (rad; linear additional axes in mm).
    pub fn joint(&self) -> [f32; 8] {
        std::array::from_fn(|i| f32::from_le_bytes(self.word(i)))
    }

    /// Write the JOINT view; the 8 trailing bytes are zeroed.
    pub fn from_joint(j: &[f32; 8]) -> Self {
        let mut p = Payload::ZERO;
        for (i, v) in j.iter().enumerate() {
            p.set_word(i, v.to_le_bytes());
        }
        p
    }

    /// JOINT view j1..j6 in rad, as f64.
    pub fn joint6_rad(&self) -> [f64; 6] {
        let j = self.joint();
        std::array::from_fn(|i| f64::from(j[i]))
    }

    /// POSE view.
    pub fn pose(&self) -> PoseMm {
        let f = |i| f32::from_le_bytes(self.word(i));
        PoseMm {
            xyz_mm: [f(0), f(1), f(2)],
            abc_rad: [f(3), f(4), f(5)],
            l: [f(6), f(7)],
            sflg1: u32::from_le_bytes(self.word(8)),
            sflg2: u32::from_le_bytes(self.word(9)),
        }
    }

    /// Write the POSE view.
    pub fn from_pose(pose: &PoseMm) -> Self {
        let mut p = Payload::ZERO;
        let floats = [
            pose.xyz_mm[0],
            pose.xyz_mm[1],
            pose.xyz_mm[2],
            pose.abc_rad[0],
            pose.abc_rad[1],
            pose.abc_rad[2],
            pose.l[0],
            pose.l[1],
        ];
        for (i, v) in floats.iter().enumerate() {
            p.set_word(i, v.to_le_bytes());
        }
        p.set_word(8, pose.sflg1.to_le_bytes());
        p.set_word(9, pose.sflg2.to_le_bytes());
        p
    }

    /// PULSE / integer view: 8 × i32 (the trailing 8 bytes are not part of the view).
    pub fn integers(&self) -> [i32; 8] {
        std::array::from_fn(|i| i32::from_le_bytes(self.word(i)))
    }

    /// Write the PULSE / integer view; the 8 trailing bytes are zeroed.
    pub fn from_integers(v: &[i32; 8]) -> Self {
        let mut p = Payload::ZERO;
        for (i, x) in v.iter().enumerate() {
            p.set_word(i, x.to_le_bytes());
        }
        p
    }
}

/// One decoded Mxt datagram. Reserve words are written as zero and ignored on decode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Packet {
    /// `Command`.
    pub command: Command,
    /// `SendType`: type of the command in `dat` (PC→controller) or of the reply data.
    pub send_type: DataType,
    /// `RecvType`: monitor type wanted in slot 0 (`dat` in the reply).
    pub recv_type: DataType,
    /// `dat`: the command (PC→controller) or monitor data 0 (reply).
    pub dat: Payload,
    /// `SendIOType`.
    pub send_io_type: IoType,
    /// `RecvIOType`.
    pub recv_io_type: IoType,
    /// `BitTop`: first bit of the 16-bit IO window.
    pub bit_top: u16,
    /// `BitMask`: output write mask (commanding only).
    pub bit_mask: u16,
    /// `IoData`: output value (command) or IO read back (reply).
    pub io_data: u16,
    /// `TCount`: reply-only timeout counter.
    pub t_count: u16,
    /// `CCount`: communication counter.
    pub c_count: u32,
    /// `RecvType1`.
    pub recv_type1: DataType,
    /// `dat1`.
    pub dat1: Payload,
    /// `RecvType2`.
    pub recv_type2: DataType,
    /// `dat2`.
    pub dat2: Payload,
    /// `RecvType3`.
    pub recv_type3: DataType,
    /// `dat3`.
    pub dat3: Payload,
}

impl Default for Packet {
    fn default() -> Self {
        Packet::null()
    }
}

impl Packet {
    /// An all-NULL packet (no command, no monitor request).
    pub const fn null() -> Self {
        Packet {
            command: Command::Null,
            send_type: DataType::Null,
            recv_type: DataType::Null,
            dat: Payload::ZERO,
            send_io_type: IoType::Null,
            recv_io_type: IoType::Null,
            bit_top: 0,
            bit_mask: 0,
            io_data: 0,
            t_count: 0,
            c_count: 0,
            recv_type1: DataType::Null,
            dat1: Payload::ZERO,
            recv_type2: DataType::Null,
            dat2: Payload::ZERO,
            recv_type3: DataType::Null,
            dat3: Payload::ZERO,
        }
    }

    /// The four monitor slots as (type, payload), slot 0 first.
    pub fn slots(&self) -> [(DataType, &Payload); 4] {
        [
            (self.recv_type, &self.dat),
            (self.recv_type1, &self.dat1),
            (self.recv_type2, &self.dat2),
            (self.recv_type3, &self.dat3),
        ]
    }

    /// The first monitor slot carrying `kind`, if any.
    pub fn monitor(&self, kind: DataType) -> Option<&Payload> {
        if kind == DataType::Null {
            return None;
        }
        self.slots()
            .into_iter()
            .find(|(t, _)| *t == kind)
            .map(|(_, p)| p)
    }
}

/// Why a datagram is not an Mxt packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum PacketError {
    /// The datagram is not exactly 196 bytes.
    #[error("Mxt datagram has {len} bytes, expected {PACKET_LEN}")]
    Length {
        /// Received length.
        len: usize,
    },
    /// `Command` is not 0, 1 or 255.
    #[error("unknown Mxt Command code {code}")]
    Command {
        /// Received code.
        code: u16,
    },
    /// A type field holds a code outside 0–11.
    #[error("unknown data type code {code} in field {field}")]
    DataType {
        /// Field name as in the C struct.
        field: &'static str,
        /// Received code.
        code: u16,
    },
    /// An IO type field holds a code outside 0–2.
    #[error("unknown IO type code {code} in field {field}")]
    IoType {
        /// Field name as in the C struct.
        field: &'static str,
        /// Received code.
        code: u16,
    },
}

fn put_u16(buf: &mut [u8; PACKET_LEN], at: usize, v: u16) {
    buf[at..at + 2].copy_from_slice(&v.to_le_bytes());
}

fn put_u32(buf: &mut [u8; PACKET_LEN], at: usize, v: u32) {
    buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn put_payload(buf: &mut [u8; PACKET_LEN], at: usize, p: &Payload) {
    buf[at..at + PAYLOAD_LEN].copy_from_slice(&p.0);
}

/// Encode `p` into `buf`. Every byte of `buf` is written (reserve words as zero).
pub fn encode(p: &Packet, buf: &mut [u8; PACKET_LEN]) {
    use offset::*;
    put_u16(buf, COMMAND, p.command.code());
    put_u16(buf, SEND_TYPE, p.send_type.code());
    put_u16(buf, RECV_TYPE, p.recv_type.code());
    put_u16(buf, RESERVE0, 0);
    put_payload(buf, DAT0, &p.dat);
    put_u16(buf, SEND_IO_TYPE, p.send_io_type.code());
    put_u16(buf, RECV_IO_TYPE, p.recv_io_type.code());
    put_u16(buf, BIT_TOP, p.bit_top);
    put_u16(buf, BIT_MASK, p.bit_mask);
    put_u16(buf, IO_DATA, p.io_data);
    put_u16(buf, T_COUNT, p.t_count);
    put_u32(buf, C_COUNT, p.c_count);
    put_u16(buf, RECV_TYPE1, p.recv_type1.code());
    put_u16(buf, RESERVE1, 0);
    put_payload(buf, DAT1, &p.dat1);
    put_u16(buf, RECV_TYPE2, p.recv_type2.code());
    put_u16(buf, RESERVE2, 0);
    put_payload(buf, DAT2, &p.dat2);
    put_u16(buf, RECV_TYPE3, p.recv_type3.code());
    put_u16(buf, RESERVE3, 0);
    put_payload(buf, DAT3, &p.dat3);
}

fn get_u16(b: &[u8; PACKET_LEN], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn get_u32(b: &[u8; PACKET_LEN], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn get_payload(b: &[u8; PACKET_LEN], at: usize) -> Payload {
    let mut p = [0u8; PAYLOAD_LEN];
    p.copy_from_slice(&b[at..at + PAYLOAD_LEN]);
    Payload(p)
}

fn get_type(b: &[u8; PACKET_LEN], at: usize, field: &'static str) -> Result<DataType, PacketError> {
    let code = get_u16(b, at);
    DataType::from_code(code).ok_or(PacketError::DataType { field, code })
}

fn get_io(b: &[u8; PACKET_LEN], at: usize, field: &'static str) -> Result<IoType, PacketError> {
    let code = get_u16(b, at);
    IoType::from_code(code).ok_or(PacketError::IoType { field, code })
}

/// Decode one datagram. Rejects any length other than 196 and any unknown code.
pub fn decode(datagram: &[u8]) -> Result<Packet, PacketError> {
    use offset::*;
    let b: &[u8; PACKET_LEN] = datagram.try_into().map_err(|_| PacketError::Length {
        len: datagram.len(),
    })?;
    let code = get_u16(b, COMMAND);
    let command = Command::from_code(code).ok_or(PacketError::Command { code })?;
    Ok(Packet {
        command,
        send_type: get_type(b, SEND_TYPE, "SendType")?,
        recv_type: get_type(b, RECV_TYPE, "RecvType")?,
        dat: get_payload(b, DAT0),
        send_io_type: get_io(b, SEND_IO_TYPE, "SendIOType")?,
        recv_io_type: get_io(b, RECV_IO_TYPE, "RecvIOType")?,
        bit_top: get_u16(b, BIT_TOP),
        bit_mask: get_u16(b, BIT_MASK),
        io_data: get_u16(b, IO_DATA),
        t_count: get_u16(b, T_COUNT),
        c_count: get_u32(b, C_COUNT),
        recv_type1: get_type(b, RECV_TYPE1, "RecvType1")?,
        dat1: get_payload(b, DAT1),
        recv_type2: get_type(b, RECV_TYPE2, "RecvType2")?,
        dat2: get_payload(b, DAT2),
        recv_type3: get_type(b, RECV_TYPE3, "RecvType3")?,
        dat3: get_payload(b, DAT3),
    })
}

#[cfg(test)]
mod tests {
    //! Codec tests: hand-written byte offsets, roundtrip identity, robustness to garbage.
    use super::*;
    use proptest::prelude::*;

    /// A packet with a distinct, recognisable value in every field.
    fn sample() -> Packet {
        Packet {
            command: Command::Move,
            send_type: DataType::Joint,
            recv_type: DataType::FbJoint,
            dat: Payload::from_joint(&[1.0, -2.0, 0.5, 0.0, 0.25, 3.0, 0.0, 0.0]),
            send_io_type: IoType::Out,
            recv_io_type: IoType::In,
            bit_top: 900,
            bit_mask: 0x00FF,
            io_data: 0x0102,
            t_count: 0xBEEF,
            c_count: 0x1234_5678,
            recv_type1: DataType::FbPose,
            dat1: Payload::from_pose(&PoseMm {
                xyz_mm: [100.0, -200.0, 300.0],
                abc_rad: [0.5, -0.25, 1.0],
                l: [0.0, 0.0],
                sflg1: 7,
                sflg2: 0xA0B0_C0D0,
            }),
            recv_type2: DataType::FJoint,
            dat2: Payload::from_joint(&[0.0; 8]),
            recv_type3: DataType::FbkCur,
            dat3: Payload::from_integers(&[1, -1, 100, -100, 0, 42, 0, 0]),
        }
    }

    #[test]
    fn every_field_lands_at_its_documented_offset() {
        let mut buf = [0xAAu8; PACKET_LEN];
        encode(&sample(), &mut buf);
        // Header: Command=1, SendType=2, RecvType=8, reserve=0.
        assert_eq!(&buf[0..8], &[1, 0, 2, 0, 8, 0, 0, 0]);
        // dat: f32 LE 1.0 = 00 00 80 3F, -2.0 = 00 00 00 C0, 0.5 = 00 00 00 3F.
        assert_eq!(&buf[8..12], &[0x00, 0x00, 0x80, 0x3F]);
        assert_eq!(&buf[12..16], &[0x00, 0x00, 0x00, 0xC0]);
        assert_eq!(&buf[16..20], &[0x00, 0x00, 0x00, 0x3F]);
        // j6 = 3.0 = 00 00 40 40 at 8 + 5*4 = 28.
        assert_eq!(&buf[28..32], &[0x00, 0x00, 0x40, 0x40]);
        assert_eq!(&buf[40..48], &[0; 8]);
        // IO window: SendIOType=1 @48, RecvIOType=2 @50, BitTop=900 (0x0384) @52,
        // BitMask=0x00FF @54, IoData=0x0102 @56, TCount=0xBEEF @58, CCount @60.
        assert_eq!(
            &buf[48..64],
            &[
                1, 0, 2, 0, 0x84, 0x03, 0xFF, 0x00, 0x02, 0x01, 0xEF, 0xBE, 0x78, 0x56, 0x34, 0x12
            ]
        );
        // RecvType1=7 @64, reserve1 @66.
        assert_eq!(&buf[64..68], &[7, 0, 0, 0]);
        // dat1 POSE: x=100.0 = 00 00 C8 42 @68; sflg1=7 @100; sflg2 @104.
        assert_eq!(&buf[68..72], &[0x00, 0x00, 0xC8, 0x42]);
        assert_eq!(&buf[100..104], &[7, 0, 0, 0]);
        assert_eq!(&buf[104..108], &[0xD0, 0xC0, 0xB0, 0xA0]);
        // RecvType2=5 @108, dat2 zeros.
        assert_eq!(&buf[108..112], &[5, 0, 0, 0]);
        assert_eq!(&buf[112..152], &[0; 40]);
        // RecvType3=11 @152; dat3 integers: 1, -1, 100 @156.
        assert_eq!(&buf[152..156], &[11, 0, 0, 0]);
        assert_eq!(&buf[156..160], &[1, 0, 0, 0]);
        assert_eq!(&buf[160..164], &[0xFF, 0xFF, 0xFF, 0xFF]);
        assert_eq!(&buf[164..168], &[100, 0, 0, 0]);
        assert_eq!(&buf[176..180], &[42, 0, 0, 0]);
        assert_eq!(&buf[188..196], &[0; 8]);
    }

    #[test]
    fn end_command_is_255() {
        let mut buf = [0u8; PACKET_LEN];
        let p = Packet {
            command: Command::End,
            ..Packet::null()
        };
        encode(&p, &mut buf);
        assert_eq!(&buf[0..2], &[255, 0]);
    }

    #[test]
    fn wrong_lengths_are_rejected_with_the_length() {
        for len in [0usize, 1, 195, 197, 392] {
            let v = vec![0u8; len];
            assert_eq!(decode(&v), Err(PacketError::Length { len }));
        }
        assert!(decode(&[0u8; PACKET_LEN]).is_ok());
    }

    #[test]
    fn unknown_codes_are_rejected_with_the_field() {
        let mut buf = [0u8; PACKET_LEN];
        encode(&sample(), &mut buf);
        let mut bad = buf;
        bad[0] = 2;
        assert_eq!(decode(&bad), Err(PacketError::Command { code: 2 }));
        let mut bad = buf;
        bad[offset::RECV_TYPE2] = 12;
        assert_eq!(
            decode(&bad),
            Err(PacketError::DataType {
                field: "RecvType2",
                code: 12
            })
        );
        let mut bad = buf;
        bad[offset::RECV_IO_TYPE] = 3;
        assert_eq!(
            decode(&bad),
            Err(PacketError::IoType {
                field: "RecvIOType",
                code: 3
            })
        );
    }

    #[test]
    fn monitor_finds_the_slot_by_type() {
        let p = sample();
        assert_eq!(
            p.monitor(DataType::FbJoint).map(|d| d.joint()[5]),
            Some(3.0)
        );
        assert_eq!(p.monitor(DataType::FbPose).map(|d| d.pose().sflg1), Some(7));
        assert_eq!(
            p.monitor(DataType::FbkCur).map(|d| d.integers()[5]),
            Some(42)
        );
        assert!(p.monitor(DataType::FbPulse).is_none());
        assert!(p.monitor(DataType::Null).is_none());
    }

    #[test]
    fn pose_si_conversion_is_mm_to_m() {
        let pose = PoseMm {
            xyz_mm: [1000.0, -250.0, 5.0],
            abc_rad: [0.1, 0.2, 0.3],
            ..PoseMm::default()
        };
        let si = pose.to_si();
        assert!((si.p_m[0] - 1.0).abs() < 1e-9);
        assert!((si.p_m[1] + 0.25).abs() < 1e-9);
        assert!((si.p_m[2] - 0.005).abs() < 1e-9);
        let back = PoseMm::from_si(&si, 0, 0);
        assert_eq!(back.xyz_mm, pose.xyz_mm);
    }

    fn any_type() -> impl Strategy<Value = DataType> {
        (0u16..12).prop_map(|c| DataType::from_code(c).unwrap_or(DataType::Null))
    }

    fn any_io() -> impl Strategy<Value = IoType> {
        (0u16..3).prop_map(|c| IoType::from_code(c).unwrap_or(IoType::Null))
    }

    fn any_command() -> impl Strategy<Value = Command> {
        prop_oneof![Just(Command::Null), Just(Command::Move), Just(Command::End)]
    }

    fn any_payload() -> impl Strategy<Value = Payload> {
        proptest::array::uniform32(any::<u8>()).prop_flat_map(|head| {
            proptest::array::uniform8(any::<u8>()).prop_map(move |tail| {
                let mut p = [0u8; PAYLOAD_LEN];
                p[..32].copy_from_slice(&head);
                p[32..].copy_from_slice(&tail);
                Payload(p)
            })
        })
    }

    prop_compose! {
        fn any_packet()(
            command in any_command(),
            types in proptest::array::uniform5(any_type()),
            ios in proptest::array::uniform2(any_io()),
            words in proptest::array::uniform4(any::<u16>()),
            c_count in any::<u32>(),
            dats in proptest::array::uniform4(any_payload()),
        ) -> Packet {
            Packet {
                command,
                send_type: types[0],
                recv_type: types[1],
                dat: dats[0],
                send_io_type: ios[0],
                recv_io_type: ios[1],
                bit_top: words[0],
                bit_mask: words[1],
                io_data: words[2],
                t_count: words[3],
                c_count,
                recv_type1: types[2],
                dat1: dats[1],
                recv_type2: types[3],
                dat2: dats[2],
                recv_type3: types[4],
                dat3: dats[3],
            }
        }
    }

    proptest! {
        #[test]
        fn encode_decode_is_identity(p in any_packet()) {
            let mut buf = [0u8; PACKET_LEN];
            encode(&p, &mut buf);
            prop_assert_eq!(decode(&buf), Ok(p));
        }

        #[test]
        fn joint_view_roundtrips_finite_values(j in proptest::array::uniform8(-1e6f32..1e6f32)) {
            prop_assert_eq!(Payload::from_joint(&j).joint(), j);
        }

        #[test]
        fn arbitrary_datagrams_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            match decode(&bytes) {
                Ok(p) => {
                    // Re-encoding reproduces every non-reserve byte.
                    let mut buf = [0u8; PACKET_LEN];
                    encode(&p, &mut buf);
                    for (i, (a, b)) in buf.iter().zip(bytes.iter()).enumerate() {
                        let reserve = [offset::RESERVE0, offset::RESERVE1, offset::RESERVE2,
                            offset::RESERVE3].iter().any(|r| i == *r || i == *r + 1);
                        if !reserve {
                            prop_assert_eq!(a, b, "byte {}", i);
                        }
                    }
                }
                Err(PacketError::Length { len }) => prop_assert!(len != PACKET_LEN),
                Err(_) => prop_assert_eq!(bytes.len(), PACKET_LEN),
            }
        }

        #[test]
        fn almost_valid_datagrams_decode_or_fail_typed(
            bytes in proptest::collection::vec(0u8..13, PACKET_LEN..=PACKET_LEN)
        ) {
            // Small byte values hit the valid-code ranges often: decode succeeds exactly when
            // every code field holds a valid code.
            let u16_at = |at: usize| u16::from_le_bytes([bytes[at], bytes[at + 1]]);
            let types_ok = [offset::SEND_TYPE, offset::RECV_TYPE, offset::RECV_TYPE1,
                offset::RECV_TYPE2, offset::RECV_TYPE3].iter().all(|&at| u16_at(at) < 12);
            let io_ok = [offset::SEND_IO_TYPE, offset::RECV_IO_TYPE].iter().all(|&at| u16_at(at) < 3);
            let cmd_ok = matches!(u16_at(offset::COMMAND), 0 | 1 | 255);
            prop_assert_eq!(decode(&bytes).is_ok(), types_ok && io_ok && cmd_ok);
        }
    }
}
