//! The stateless-HTTP `fusion_state`: the anchor of a sequence, signed by the server and sent
//! back by the client with its next frame, so that the server keeps no session.
//!
//! Token: `v1.` + base64url(payload) + `.` + base64url(HMAC-SHA256(key, "sensloc-fusion-v1" ‖
//! payload)), base64url without padding. The payload is a little-endian binary record (strings
//! with a u16 length, f64 numbers, u8 frame count). A full 8-frame state with a 36-character
//! session id, a 12-character map id and a 20-character map version seals to 682 bytes (the
//! `full_state_size` test), each further string byte adds 4/3; [`MAX_TOKEN_BYTES`] is 2048.
//!
//! The payload is not encrypted: it holds only what the client already received (its own
//! odometry and the anchor). The MAC is checked before the payload is parsed.

// `!(x <= a)` is deliberate: it is also true for NaN, which must be rejected.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fmt;

use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use base64::Engine as _;
use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::pose::CamFromWorld;

type HmacSha256 = Hmac<Sha256>;

/// Largest token `open` decodes; anything bigger is refused before decoding.
pub const MAX_TOKEN_BYTES: usize = 2048;
/// Most frame summaries a state carries (newest last).
pub const MAX_FRAMES: usize = 8;
/// How far in the future `issued_unix_s` may be (clock skew between server replicas).
pub const MAX_CLOCK_SKEW_S: f64 = 60.0;
/// Shortest secret accepted by [`StateKey::from_secret`].
pub const MIN_SECRET_BYTES: usize = 16;

const VERSION: &str = "v1";
const MAC_DOMAIN: &[u8] = b"sensloc-fusion-v1";
const KEY_DOMAIN: &[u8] = b"sensloc-fusion-state-key-v1";
const FLAG_SESSION: u8 = 1;

/// A frame that fed the state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameSummary {
    pub odom_time_s: f64,
    pub num_inliers: u32,
    /// Whether the frame's own localization agreed with the fused anchor (`None`: not localized
    /// on its own).
    pub agreed: Option<bool>,
}

/// The anchor of a sequence between two HTTP requests.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionState {
    pub map_id: String,
    pub map_version: String,
    pub session: Option<String>,
    /// When the server issued it (Unix seconds).
    pub issued_unix_s: f64,
    /// Capture time (seconds, the client's odometry clock) of the last frame that fed it.
    pub odom_time_s: f64,
    /// wxyz + t of the last frame's cam_from_odom (for the plausibility check).
    pub last_cam_from_odom: [f64; 7],
    /// wxyz + t.
    pub map_from_odom: [f64; 7],
    /// Upper triangle of the 6×6 [ω, C] covariance, row-major.
    pub covariance: [f64; 21],
    /// At most [`MAX_FRAMES`], newest last.
    pub frames: Vec<FrameSummary>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error(
        "fusion state secret is {len} bytes; at least {min} are needed (32 random bytes recommended)",
        min = MIN_SECRET_BYTES
    )]
    SecretTooShort { len: usize },
    #[error(
        "fusion_state is {len} bytes, more than the {max} a server issues; send the fusion_state of the \
         latest answer unchanged, or start a new sequence without fusion_state"
    )]
    Oversize { len: usize, max: usize },
    #[error(
        "fusion_state is not a valid token ({reason}); send the fusion_state of the latest answer \
         unchanged, or start a new sequence without fusion_state"
    )]
    Malformed { reason: &'static str },
    #[error(
        "fusion_state version {found:?} is not supported (this server reads {VERSION}); start a new \
         sequence without fusion_state"
    )]
    UnsupportedVersion { found: String },
    #[error(
        "fusion_state failed its integrity check (altered, or issued by another server or under another \
         key); send the fusion_state of the latest answer unchanged, or start a new sequence without \
         fusion_state"
    )]
    BadMac,
    #[error(
        "fusion_state was issued for map {found_map:?} version {found_version:?}, not map {expected_map:?} \
         version {expected_version:?}; start a new sequence without fusion_state"
    )]
    WrongMap { found_map: String, found_version: String, expected_map: String, expected_version: String },
    #[error(
        "fusion_state was issued {age_s:.0} s ago, more than the {max_age_s:.0} s allowed; start a new \
         sequence without fusion_state"
    )]
    Expired { age_s: f64, max_age_s: f64 },
    #[error(
        "fusion_state was issued {ahead_s:.0} s in the future (more than the {MAX_CLOCK_SKEW_S} s clock skew \
         allowed); start a new sequence without fusion_state"
    )]
    FromFuture { ahead_s: f64 },
    #[error("fusion_state field {field} is not a finite number; start a new sequence without fusion_state")]
    NonFinite { field: &'static str },
    #[error(
        "fusion_state holds {count} frames, more than {max}; send the fusion_state of the latest answer, \
         or start a new sequence without fusion_state"
    )]
    TooManyFrames { count: usize, max: usize },
}

/// The HMAC-SHA256 key that signs fusion states.
#[derive(Clone)]
pub struct StateKey([u8; 32]);

impl StateKey {
    /// Derives the key from a configured secret (≥ [`MIN_SECRET_BYTES`]); the same secret gives the
    /// same key, so tokens survive a restart and are shared by replicas.
    pub fn from_secret(bytes: &[u8]) -> Result<Self, StateError> {
        if bytes.len() < MIN_SECRET_BYTES {
            return Err(StateError::SecretTooShort { len: bytes.len() });
        }
        let mut mac = HmacSha256::new_from_slice(bytes).expect("HMAC takes keys of any length");
        mac.update(KEY_DOMAIN);
        Ok(Self(mac.finalize().into_bytes().into()))
    }

    /// A fresh key (tokens die with the process).
    pub fn random() -> Self {
        Self(rand::random())
    }

    fn mac(&self, payload: &[u8]) -> HmacSha256 {
        let mut mac = HmacSha256::new_from_slice(&self.0).expect("HMAC takes keys of any length");
        mac.update(MAC_DOMAIN);
        mac.update(payload);
        mac
    }
}

impl fmt::Debug for StateKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("StateKey(..)")
    }
}

impl FusionState {
    /// The signed token. A state with more than [`MAX_FRAMES`] frames or very long strings still
    /// seals, and `open` refuses it.
    pub fn seal(&self, key: &StateKey) -> String {
        let payload = self.encode();
        let mac = key.mac(&payload).finalize().into_bytes();
        format!("{VERSION}.{}.{}", URL_SAFE_NO_PAD.encode(&payload), URL_SAFE_NO_PAD.encode(mac))
    }

    /// Checks and decodes a token: size, syntax and version, MAC, map and version, age (at most
    /// `max_age_s` old, at most [`MAX_CLOCK_SKEW_S`] in the future), finite numbers, frame count.
    pub fn open(
        token: &str,
        key: &StateKey,
        expect_map_id: &str,
        expect_map_version: &str,
        now_unix_s: f64,
        max_age_s: f64,
    ) -> Result<FusionState, StateError> {
        if token.len() > MAX_TOKEN_BYTES {
            return Err(StateError::Oversize { len: token.len(), max: MAX_TOKEN_BYTES });
        }
        let mut parts = token.split('.');
        let version = parts.next().unwrap_or_default();
        if version != VERSION {
            let numbered = version.len() > 1
                && version.len() <= 8
                && version.starts_with('v')
                && version[1..].bytes().all(|b| b.is_ascii_digit());
            return Err(if numbered {
                StateError::UnsupportedVersion { found: version.to_string() }
            } else {
                StateError::Malformed { reason: "it does not start with \"v1.\"" }
            });
        }
        let (Some(payload), Some(mac), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(StateError::Malformed { reason: "it does not have three parts separated by \".\"" });
        };
        let malformed = |reason| move |_| StateError::Malformed { reason };
        let payload = URL_SAFE_NO_PAD.decode(payload).map_err(malformed("the payload is not base64url"))?;
        let mac = URL_SAFE_NO_PAD.decode(mac).map_err(malformed("the MAC is not base64url"))?;
        key.mac(&payload).verify_slice(&mac).map_err(|_| StateError::BadMac)?;

        let state = Self::decode(&payload).ok_or(StateError::Malformed { reason: "the payload does not decode" })?;
        if state.map_id != expect_map_id || state.map_version != expect_map_version {
            return Err(StateError::WrongMap {
                found_map: state.map_id,
                found_version: state.map_version,
                expected_map: expect_map_id.to_string(),
                expected_version: expect_map_version.to_string(),
            });
        }
        if !state.issued_unix_s.is_finite() {
            return Err(StateError::NonFinite { field: "issued_unix_s" });
        }
        let age_s = now_unix_s - state.issued_unix_s;
        if -age_s > MAX_CLOCK_SKEW_S {
            return Err(StateError::FromFuture { ahead_s: -age_s });
        }
        if !(age_s <= max_age_s) {
            return Err(StateError::Expired { age_s, max_age_s });
        }
        state.check_finite()?;
        if state.frames.len() > MAX_FRAMES {
            return Err(StateError::TooManyFrames { count: state.frames.len(), max: MAX_FRAMES });
        }
        Ok(state)
    }

    /// Appends a frame, dropping the oldest beyond [`MAX_FRAMES`].
    pub fn push_frame(&mut self, frame: FrameSummary) {
        self.frames.push(frame);
        let excess = self.frames.len().saturating_sub(MAX_FRAMES);
        self.frames.drain(..excess);
    }

    fn check_finite(&self) -> Result<(), StateError> {
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let fields: [(&'static str, &[f64]); 4] = [
            ("odom_time_s", &[self.odom_time_s]),
            ("last_cam_from_odom", &self.last_cam_from_odom),
            ("map_from_odom", &self.map_from_odom),
            ("covariance", &self.covariance),
        ];
        if let Some((field, _)) = fields.iter().find(|(_, v)| !finite(v)) {
            return Err(StateError::NonFinite { field });
        }
        if !self.frames.iter().all(|f| f.odom_time_s.is_finite()) {
            return Err(StateError::NonFinite { field: "frames.odom_time_s" });
        }
        Ok(())
    }

    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(512);
        out.push(if self.session.is_some() { FLAG_SESSION } else { 0 });
        put_str(&mut out, &self.map_id);
        put_str(&mut out, &self.map_version);
        if let Some(s) = &self.session {
            put_str(&mut out, s);
        }
        let scalars = [self.issued_unix_s, self.odom_time_s];
        for v in scalars.iter().chain(&self.last_cam_from_odom).chain(&self.map_from_odom).chain(&self.covariance) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        // More than 255 frames: the count saturates and `open` refuses the state.
        let n = u8::try_from(self.frames.len()).unwrap_or(u8::MAX);
        out.push(n);
        for f in &self.frames[..n as usize] {
            out.extend_from_slice(&f.odom_time_s.to_le_bytes());
            out.extend_from_slice(&f.num_inliers.to_le_bytes());
            out.push(match f.agreed {
                None => 0,
                Some(false) => 1,
                Some(true) => 2,
            });
        }
        out
    }

    fn decode(bytes: &[u8]) -> Option<Self> {
        let mut r = Reader(bytes);
        let flags = r.u8()?;
        if flags & !FLAG_SESSION != 0 {
            return None;
        }
        let map_id = r.str()?;
        let map_version = r.str()?;
        let session = if flags & FLAG_SESSION != 0 { Some(r.str()?) } else { None };
        let issued_unix_s = r.f64()?;
        let odom_time_s = r.f64()?;
        let last_cam_from_odom = r.f64s()?;
        let map_from_odom = r.f64s()?;
        let covariance = r.f64s()?;
        let n = r.u8()?;
        let frames = (0..n)
            .map(|_| {
                let odom_time_s = r.f64()?;
                let num_inliers = u32::from_le_bytes(r.take()?);
                let agreed = match r.u8()? {
                    0 => None,
                    1 => Some(false),
                    2 => Some(true),
                    _ => return None,
                };
                Some(FrameSummary { odom_time_s, num_inliers, agreed })
            })
            .collect::<Option<Vec<_>>>()?;
        r.0.is_empty().then_some(Self {
            map_id,
            map_version,
            session,
            issued_unix_s,
            odom_time_s,
            last_cam_from_odom,
            map_from_odom,
            covariance,
            frames,
        })
    }
}

/// `[w, x, y, z, tx, ty, tz]` of a pose, as stored in a [`FusionState`].
pub fn pose_to_array(p: &CamFromWorld) -> [f64; 7] {
    let q = p.to_wxyz();
    let t = p.translation;
    [q[0], q[1], q[2], q[3], t.x, t.y, t.z]
}

/// The pose of `[w, x, y, z, tx, ty, tz]` (quaternion normalized); `None` if not finite or zero.
pub fn pose_from_array(a: &[f64; 7]) -> Option<CamFromWorld> {
    CamFromWorld::from_wxyz([a[0], a[1], a[2], a[3]], [a[4], a[5], a[6]])
}

/// The current time in Unix seconds, for `issued_unix_s` and `open`'s `now_unix_s`.
pub fn now_unix_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    // Longer than u16::MAX: truncated, and the token is far over MAX_TOKEN_BYTES anyway.
    let n = s.len().min(u16::MAX as usize);
    out.extend_from_slice(&(n as u16).to_le_bytes());
    out.extend_from_slice(&s.as_bytes()[..n]);
}

struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn bytes(&mut self, n: usize) -> Option<&[u8]> {
        if self.0.len() < n {
            return None;
        }
        let (head, tail) = self.0.split_at(n);
        self.0 = tail;
        Some(head)
    }

    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.bytes(N)?.try_into().ok()
    }

    fn u8(&mut self) -> Option<u8> {
        Some(self.take::<1>()?[0])
    }

    fn f64(&mut self) -> Option<f64> {
        Some(f64::from_le_bytes(self.take()?))
    }

    fn f64s<const N: usize>(&mut self) -> Option<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64()?;
        }
        Some(out)
    }

    fn str(&mut self) -> Option<String> {
        let n = u16::from_le_bytes(self.take()?) as usize;
        String::from_utf8(self.bytes(n)?.to_vec()).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    const NOW: f64 = 1_700_000_000.0;
    const MAX_AGE: f64 = 300.0;
    const SECRET: &[u8] = b"0123456789abcdef-test-secret";

    fn key() -> StateKey {
        StateKey::from_secret(SECRET).unwrap()
    }

    fn state(frames: usize) -> FusionState {
        let pose = CamFromWorld::new(
            UnitQuaternion::from_euler_angles(0.01, -0.02, 1.3),
            Vector3::new(123.456789012345, -98.7654321, 1.5),
        );
        let mut covariance = [0.0; 21];
        for (i, c) in covariance.iter_mut().enumerate() {
            *c = 1e-4 * (i as f64 + 1.0).sqrt() - 3e-5;
        }
        FusionState {
            map_id: "campus-north".into(),
            map_version: "2024-05-01T12:00:00Z".into(),
            session: Some("6F9619FF-8B86-D011-B42D-00C04FC964FF".into()),
            issued_unix_s: NOW - 0.25,
            odom_time_s: 4567.891234,
            last_cam_from_odom: pose_to_array(&pose),
            map_from_odom: [0.9, 0.001, -0.002, 0.43588989, 512.25, -1024.125, 3.0625],
            covariance,
            frames: (0..frames)
                .map(|i| FrameSummary {
                    odom_time_s: 4567.891234 - 0.7 * i as f64,
                    num_inliers: 100 + 37 * i as u32,
                    agreed: [None, Some(true), Some(false)][i % 3],
                })
                .collect(),
        }
    }

    fn open(token: &str, key: &StateKey) -> Result<FusionState, StateError> {
        FusionState::open(token, key, "campus-north", "2024-05-01T12:00:00Z", NOW, MAX_AGE)
    }

    fn parts(token: &str) -> (Vec<u8>, Vec<u8>) {
        let p: Vec<&str> = token.split('.').collect();
        (URL_SAFE_NO_PAD.decode(p[1]).unwrap(), URL_SAFE_NO_PAD.decode(p[2]).unwrap())
    }

    fn join(payload: &[u8], mac: &[u8]) -> String {
        format!("v1.{}.{}", URL_SAFE_NO_PAD.encode(payload), URL_SAFE_NO_PAD.encode(mac))
    }

    /// Signs an arbitrary payload as the server would (for states `seal` cannot produce).
    fn sign(payload: &[u8], key: &StateKey) -> String {
        join(payload, &key.mac(payload).finalize().into_bytes())
    }

    #[test]
    fn round_trip() {
        for (n, session) in [(0, None), (1, Some("s".to_string())), (MAX_FRAMES, None)] {
            let mut s = state(n);
            s.session = session;
            let token = s.seal(&key());
            assert!(token.starts_with("v1."));
            assert_eq!(open(&token, &key()).unwrap(), s);
            // Deterministic.
            assert_eq!(s.seal(&key()), token);
        }
        let s = state(2);
        let back = pose_from_array(&s.last_cam_from_odom).unwrap();
        assert_eq!(pose_to_array(&back), s.last_cam_from_odom);
    }

    #[test]
    fn full_state_size() {
        let token = state(MAX_FRAMES).seal(&key());
        println!("full {MAX_FRAMES}-frame fusion_state: {} bytes", token.len());
        assert!(token.len() <= 800, "{}", token.len());
        assert!(token.len() < MAX_TOKEN_BYTES);
    }

    #[test]
    fn every_payload_or_mac_byte_tamper_fails_the_mac() {
        let token = state(MAX_FRAMES).seal(&key());
        let (payload, mac) = parts(&token);
        for mask in [0x01u8, 0x80, 0xff] {
            for i in 0..payload.len() {
                let mut p = payload.clone();
                p[i] ^= mask;
                assert_eq!(open(&join(&p, &mac), &key()), Err(StateError::BadMac), "payload byte {i}");
            }
            for i in 0..mac.len() {
                let mut m = mac.clone();
                m[i] ^= mask;
                assert_eq!(open(&join(&payload, &m), &key()), Err(StateError::BadMac), "mac byte {i}");
            }
        }
        // Truncated or extended parts too.
        assert_eq!(open(&join(&payload[1..], &mac), &key()), Err(StateError::BadMac));
        assert_eq!(open(&join(&payload, &mac[..31]), &key()), Err(StateError::BadMac));
        assert_eq!(open(&join(&[payload.as_slice(), &[0]].concat(), &mac), &key()), Err(StateError::BadMac));
    }

    #[test]
    fn every_token_character_tamper_fails() {
        let token = state(3).seal(&key());
        let bytes = token.as_bytes();
        let replacements: Vec<u8> = (b'A'..=b'Z').chain(b'a'..=b'z').chain(b'0'..=b'9').chain(*b"-_.=+/ ").collect();
        for i in 0..bytes.len() {
            for &c in &replacements {
                if bytes[i] == c {
                    continue;
                }
                let mut t = bytes.to_vec();
                t[i] = c;
                let t = String::from_utf8(t).unwrap();
                assert!(open(&t, &key()).is_err(), "char {i} -> {}", c as char);
            }
        }
    }

    #[test]
    fn other_key_fails() {
        let token = state(2).seal(&key());
        let other = StateKey::from_secret(b"0123456789abcdef-other-secret").unwrap();
        assert_eq!(open(&token, &other), Err(StateError::BadMac));
        assert_eq!(open(&token, &StateKey::random()), Err(StateError::BadMac));
        assert_eq!(open(&state(1).seal(&StateKey::random()), &StateKey::random()), Err(StateError::BadMac));
    }

    #[test]
    fn same_secret_after_restart_opens() {
        let token = state(2).seal(&StateKey::from_secret(SECRET).unwrap());
        // A new process reading the same configured secret.
        let restarted = StateKey::from_secret(b"0123456789abcdef-test-secret").unwrap();
        assert_eq!(open(&token, &restarted).unwrap(), state(2));
        let r = StateKey::random();
        assert_eq!(open(&state(1).seal(&r), &r).unwrap(), state(1));
    }

    #[test]
    fn short_secret_is_refused() {
        let e = StateKey::from_secret(b"0123456789abcde").unwrap_err();
        assert_eq!(e, StateError::SecretTooShort { len: 15 });
        assert!(e.to_string().contains("at least 16"), "{e}");
        assert_eq!(format!("{:?}", key()), "StateKey(..)");
    }

    #[test]
    fn other_map_or_version_fails() {
        let token = state(2).seal(&key());
        for (map, version) in [("campus-south", "2024-05-01T12:00:00Z"), ("campus-north", "2024-06-01T12:00:00Z")] {
            let e = FusionState::open(&token, &key(), map, version, NOW, MAX_AGE).unwrap_err();
            assert!(matches!(e, StateError::WrongMap { .. }), "{e}");
            assert!(e.to_string().contains("start a new sequence without fusion_state"), "{e}");
        }
    }

    #[test]
    fn too_old_or_from_the_future_fails() {
        let token = state(2).seal(&key());
        let at = |now| FusionState::open(&token, &key(), "campus-north", "2024-05-01T12:00:00Z", now, MAX_AGE);
        let issued = NOW - 0.25;
        at(issued + MAX_AGE).unwrap();
        assert!(matches!(at(issued + MAX_AGE + 1.0), Err(StateError::Expired { .. })));
        at(issued - MAX_CLOCK_SKEW_S).unwrap();
        assert!(matches!(at(issued - MAX_CLOCK_SKEW_S - 1.0), Err(StateError::FromFuture { .. })));
        let nan = FusionState::open(&token, &key(), "campus-north", "2024-05-01T12:00:00Z", NOW, f64::NAN);
        assert!(matches!(nan, Err(StateError::Expired { .. })));
    }

    #[test]
    fn non_finite_numbers_fail() {
        let mut s = state(2);
        s.covariance[7] = f64::NAN;
        assert_eq!(open(&s.seal(&key()), &key()), Err(StateError::NonFinite { field: "covariance" }));
        let mut s = state(2);
        s.frames[1].odom_time_s = f64::INFINITY;
        assert_eq!(open(&s.seal(&key()), &key()), Err(StateError::NonFinite { field: "frames.odom_time_s" }));
        let mut s = state(2);
        s.issued_unix_s = f64::NAN;
        assert_eq!(open(&s.seal(&key()), &key()), Err(StateError::NonFinite { field: "issued_unix_s" }));
        let mut s = state(0);
        s.map_from_odom[4] = f64::NEG_INFINITY;
        assert_eq!(open(&s.seal(&key()), &key()), Err(StateError::NonFinite { field: "map_from_odom" }));
    }

    #[test]
    fn too_many_frames_fails() {
        let s = state(MAX_FRAMES + 1);
        let e = open(&s.seal(&key()), &key()).unwrap_err();
        assert_eq!(e, StateError::TooManyFrames { count: MAX_FRAMES + 1, max: MAX_FRAMES });
        let mut s = state(MAX_FRAMES);
        s.push_frame(FrameSummary { odom_time_s: 9999.0, num_inliers: 1, agreed: Some(true) });
        assert_eq!(s.frames.len(), MAX_FRAMES);
        assert_eq!(s.frames.last().unwrap().odom_time_s, 9999.0);
        assert_eq!(s.frames[0], state(MAX_FRAMES).frames[1]);
        open(&s.seal(&key()), &key()).unwrap();
    }

    #[test]
    fn oversize_fails_before_decoding() {
        let e = open(&"x".repeat(MAX_TOKEN_BYTES + 1), &key()).unwrap_err();
        assert_eq!(e, StateError::Oversize { len: MAX_TOKEN_BYTES + 1, max: MAX_TOKEN_BYTES });
        let mut s = state(MAX_FRAMES);
        s.session = Some("s".repeat(MAX_TOKEN_BYTES));
        assert!(matches!(open(&s.seal(&key()), &key()), Err(StateError::Oversize { .. })));
    }

    #[test]
    fn garbage_fails() {
        let malformed = |t: &str| matches!(open(t, &key()), Err(StateError::Malformed { .. }));
        for t in ["", ".", "v1", "v1.", "v1.AAAA", "v1.AA.AA.AA", "v1.!!.AA", "v1.AA.!!", "hello", "V1.AA.AA"] {
            assert!(malformed(t), "{t:?}");
        }
        let e = open("v2.AA.AA", &key()).unwrap_err();
        assert_eq!(e, StateError::UnsupportedVersion { found: "v2".into() });
        assert!(e.to_string().contains("v1"), "{e}");
        assert_eq!(open("v1.AA.AA", &key()), Err(StateError::BadMac));
        assert_eq!(open("v1..", &key()), Err(StateError::BadMac));
    }

    #[test]
    fn signed_but_undecodable_payload_is_malformed() {
        let good = state(2).encode();
        for bad in
            [vec![], vec![0], vec![2u8, 0, 0, 0, 0], [good.as_slice(), &[0]].concat(), good[..good.len() - 1].to_vec()]
        {
            assert_eq!(
                open(&sign(&bad, &key()), &key()),
                Err(StateError::Malformed { reason: "the payload does not decode" }),
                "{bad:?}"
            );
        }
        assert_eq!(open(&sign(&good, &key()), &key()).unwrap(), state(2));
    }
}
