//! A TensorBoard event-file writer for scalars, written from the file format
//! (no TensorFlow or protobuf crate needed).
//!
//! The file is a sequence of TFRecords: `u64 length (LE)`, `u32 masked
//! CRC-32C of the length bytes`, the payload, `u32 masked CRC-32C of the
//! payload`. Each payload is an `Event` protobuf message; the first carries
//! `file_version = "brain.Event:2"`, the others a `Summary` with one
//! `Value { tag, simple_value }` per scalar. TensorBoard finds files named
//! `events.out.tfevents.*` in the run folder.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli), reflected, polynomial 0x82F63B78.
pub fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

/// The CRC masking TFRecord uses.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return;
        }
        out.push(b | 0x80);
    }
}

fn bytes_field(out: &mut Vec<u8>, field: u32, data: &[u8]) {
    varint(out, ((field << 3) | 2) as u64);
    varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

/// Encode an `Event` with wall time, step and either a file version or a
/// summary of scalars.
fn event(
    wall_time: f64,
    step: i64,
    file_version: Option<&str>,
    scalars: &[(&str, f32)],
) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(0x09); // field 1, fixed64: wall_time
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(0x10); // field 2, varint: step
    varint(&mut e, step as u64);
    if let Some(v) = file_version {
        bytes_field(&mut e, 3, v.as_bytes());
    }
    if !scalars.is_empty() {
        let mut summary = Vec::new();
        for (tag, value) in scalars {
            let mut val = Vec::new();
            bytes_field(&mut val, 1, tag.as_bytes()); // tag
            val.push(0x15); // field 2, fixed32: simple_value
            val.extend_from_slice(&value.to_le_bytes());
            bytes_field(&mut summary, 1, &val);
        }
        bytes_field(&mut e, 5, &summary);
    }
    e
}

/// Writes scalar summaries to an event file.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Create `dir/events.out.tfevents.<unix seconds>.ether`.
    ///
    /// # Errors
    /// If the file cannot be created or written.
    pub fn create(dir: &Path) -> io::Result<Self> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let path = dir.join(format!("events.out.tfevents.{}.ether", now.as_secs()));
        let mut w = Self {
            out: BufWriter::new(File::create(&path)?),
            path,
        };
        w.record(&event(now.as_secs_f64(), 0, Some("brain.Event:2"), &[]))?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, payload: &[u8]) -> io::Result<()> {
        let len = (payload.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(payload)?;
        self.out.write_all(&masked_crc(payload).to_le_bytes())
    }

    /// Write one event holding all `scalars` at `step`.
    pub fn scalars(&mut self, step: i64, scalars: &[(&str, f32)]) -> io::Result<()> {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_secs_f64();
        self.record(&event(t, step, None, scalars))
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

/// Read back the scalars of an event file: `(step, tag, value)` in file order.
/// Checks every CRC; used by tests and by `ether` tools that summarise runs.
///
/// # Errors
/// On a truncated record, a CRC mismatch or malformed protobuf.
pub fn read_scalars(path: &Path) -> Result<Vec<(i64, String, f32)>, String> {
    let data = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut pos = 0;
    let mut out = Vec::new();
    let bad = |what: &str, at: usize| format!("{}: {what} at byte {at}", path.display());
    while pos < data.len() {
        if pos + 12 > data.len() {
            return Err(bad("truncated record header", pos));
        }
        let len_bytes = &data[pos..pos + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(data[pos + 8..pos + 12].try_into().expect("4 bytes"));
        if crc != masked_crc(len_bytes) {
            return Err(bad("length CRC mismatch", pos));
        }
        let start = pos + 12;
        if start + len + 4 > data.len() {
            return Err(bad("truncated record", pos));
        }
        let payload = &data[start..start + len];
        let crc = u32::from_le_bytes(data[start + len..start + len + 4].try_into().expect("4"));
        if crc != masked_crc(payload) {
            return Err(bad("payload CRC mismatch", pos));
        }
        decode_event(payload, &mut out).map_err(|e| bad(&e, start))?;
        pos = start + len + 4;
    }
    Ok(out)
}

fn read_varint(b: &[u8], pos: &mut usize) -> Result<u64, String> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*pos).ok_or("truncated varint")?;
        *pos += 1;
        v |= ((byte & 0x7f) as u64) << shift;
        if byte & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err("varint too long".into())
}

/// One protobuf field: (field number, wire type, bytes for length-delimited and
/// fixed fields, value for varints).
type Field<'a> = (u32, u8, &'a [u8], u64);

/// The fields of a protobuf message, in order.
fn fields(b: &[u8]) -> Result<Vec<Field<'_>>, String> {
    let mut pos = 0;
    let mut out = Vec::new();
    while pos < b.len() {
        let key = read_varint(b, &mut pos)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        match wire {
            0 => {
                let v = read_varint(b, &mut pos)?;
                out.push((field, wire, &b[0..0], v));
            }
            1 | 5 => {
                let n = if wire == 1 { 8 } else { 4 };
                let s = b.get(pos..pos + n).ok_or("truncated fixed field")?;
                pos += n;
                out.push((field, wire, s, 0));
            }
            2 => {
                let n = read_varint(b, &mut pos)? as usize;
                let s = b.get(pos..pos + n).ok_or("truncated bytes field")?;
                pos += n;
                out.push((field, wire, s, 0));
            }
            w => return Err(format!("unsupported wire type {w}")),
        }
    }
    Ok(out)
}

fn decode_event(b: &[u8], out: &mut Vec<(i64, String, f32)>) -> Result<(), String> {
    let f = fields(b)?;
    let step = f.iter().find(|x| x.0 == 2).map(|x| x.3 as i64).unwrap_or(0);
    for (field, _, summary, _) in f.iter().filter(|x| x.0 == 5) {
        debug_assert_eq!(*field, 5);
        for (_, _, value, _) in fields(summary)?.iter().filter(|x| x.0 == 1) {
            let vf = fields(value)?;
            let tag = vf.iter().find(|x| x.0 == 1).ok_or("value without tag")?;
            let tag = String::from_utf8(tag.2.to_vec()).map_err(|_| "tag not UTF-8")?;
            let v = vf
                .iter()
                .find(|x| x.0 == 2)
                .ok_or("value without simple_value")?;
            let v = f32::from_le_bytes(v.2.try_into().map_err(|_| "simple_value size")?);
            out.push((step, tag, v));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_vector() {
        // The standard check value of CRC-32C.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn scalars_round_trip_through_a_file() {
        let dir = std::env::temp_dir().join(format!("ether-tb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = EventWriter::create(&dir).unwrap();
        w.scalars(10, &[("train/td_loss", 0.5), ("rollout/success", 0.25)])
            .unwrap();
        w.scalars(300, &[("train/td_loss", -1.5)]).unwrap();
        w.flush().unwrap();
        let got = read_scalars(w.path()).unwrap();
        assert_eq!(
            got,
            vec![
                (10, "train/td_loss".to_string(), 0.5),
                (10, "rollout/success".to_string(), 0.25),
                (300, "train/td_loss".to_string(), -1.5)
            ]
        );
        // A flipped byte is detected.
        let mut bytes = std::fs::read(w.path()).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(w.path(), &bytes).unwrap();
        assert!(read_scalars(w.path()).unwrap_err().contains("CRC"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
