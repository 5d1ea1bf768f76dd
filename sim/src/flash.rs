//! The simulated non-volatile parameter store: one small file holding the committed image.
//!
//! Layout (little-endian): magic `CMPSFLSH` (8 bytes), format version u32, generation u64 (+1 per
//! commit), the parameter image (format 1: schema v1's 104 bytes; format 2: schema v2's 156 bytes), CRC-32C
//! u32 of everything before it. The spec's "two slots with
//! generation counters" becomes: write a temporary file, fsync it, rename it over the old one, fsync the
//! directory. A crash at any moment leaves either the old or the new file, never a mix, and a file whose CRC
//! fails at boot means factory values plus `PARAM_STORE_CORRUPT`, exactly as on the device.

use std::io::Write;
use std::path::{Path, PathBuf};

use compassd_protocol::{crc32c, ParamImage, ParamImageV2, PARAM_IMAGE_LEN, PARAM_IMAGE_LEN_V2};

const MAGIC: &[u8; 8] = b"CMPSFLSH";
const FORMAT_VERSION: u32 = 1;
/// A schema-v2 device's store: the 156-byte v2 image.
const FORMAT_VERSION_V2: u32 = 2;
const HEADER_LEN: usize = 8 + 4 + 8;

/// What was found in the store at boot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BootImage {
    /// No store yet (first power-up): factory values, no error.
    Empty,
    /// A valid committed image.
    Valid {
        /// The image (schema v1's slots).
        image: ParamImage,
        /// The whole schema-v2 image, when the store holds one (format 2).
        v2: Option<Box<ParamImageV2>>,
        /// Its generation counter.
        generation: u64,
    },
    /// The store exists but failed its checks: factory values and `PARAM_STORE_CORRUPT`.
    Corrupt,
}

/// The store file.
#[derive(Debug, Clone)]
pub struct FlashStore {
    path: PathBuf,
}

impl FlashStore {
    /// A store at `path` (created on the first commit).
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into() }
    }

    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads the committed image as the device does at power-up. I/O errors other than "not found" count as
    /// a corrupt store (the device cannot tell a dead flash from a bad CRC either).
    pub fn boot(&self) -> BootImage {
        match std::fs::read(&self.path) {
            Ok(bytes) => decode(&bytes).map_or(BootImage::Corrupt, |(image, v2, generation)| {
                BootImage::Valid {
                    image,
                    v2,
                    generation,
                }
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => BootImage::Empty,
            Err(_) => BootImage::Corrupt,
        }
    }

    /// The temporary file a write goes through before it is renamed over [`path`](Self::path).
    pub fn temp_path(&self) -> PathBuf {
        let dir = self
            .path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        let file_name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "flash".into());
        dir.join(format!(".{file_name}.tmp"))
    }

    /// A write cut short by a power loss: part of the new image reaches the temporary file, the rename
    /// never happens, so the old image stays in force (what [`boot`](Self::boot) finds).
    pub fn write_interrupted(&self, image: &ParamImage, generation: u64) -> std::io::Result<()> {
        self.write_interrupted_bytes(&encode(FORMAT_VERSION, &image.to_bytes(), generation))
    }

    /// [`write_interrupted`](Self::write_interrupted) of a schema-v2 image.
    pub fn write_interrupted_v2(
        &self,
        image: &ParamImageV2,
        generation: u64,
    ) -> std::io::Result<()> {
        self.write_interrupted_bytes(&encode(FORMAT_VERSION_V2, &image.to_bytes(), generation))
    }

    fn write_interrupted_bytes(&self, bytes: &[u8]) -> std::io::Result<()> {
        let mut f = std::fs::File::create(self.temp_path())?;
        f.write_all(bytes.get(..bytes.len() / 2).unwrap_or_default())?;
        f.sync_all()
    }

    /// Atomically replaces the stored image.
    pub fn write(&self, image: &ParamImage, generation: u64) -> std::io::Result<()> {
        self.write_bytes(&encode(FORMAT_VERSION, &image.to_bytes(), generation))
    }

    /// Atomically replaces the stored image with a schema-v2 image.
    pub fn write_v2(&self, image: &ParamImageV2, generation: u64) -> std::io::Result<()> {
        self.write_bytes(&encode(FORMAT_VERSION_V2, &image.to_bytes(), generation))
    }

    fn write_bytes(&self, bytes: &[u8]) -> std::io::Result<()> {
        let dir = self
            .path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        let tmp = self.temp_path();
        {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(bytes)?;
            f.sync_all()?;
        }
        std::fs::rename(&tmp, &self.path)?;
        // Make the rename itself durable; not every filesystem lets a directory be opened, so best effort.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

fn encode(format: u32, image: &[u8], generation: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + image.len() + 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&format.to_le_bytes());
    out.extend_from_slice(&generation.to_le_bytes());
    out.extend_from_slice(image);
    let crc = crc32c(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

fn decode(bytes: &[u8]) -> Option<(ParamImage, Option<Box<ParamImageV2>>, u64)> {
    if bytes.len() < HEADER_LEN + 4 || bytes.get(..8)? != MAGIC {
        return None;
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    if crc32c(body).to_le_bytes() != crc {
        return None;
    }
    let version = u32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?);
    let generation = u64::from_le_bytes(bytes.get(12..20)?.try_into().ok()?);
    let image = body.get(HEADER_LEN..)?;
    match (version, image.len()) {
        (FORMAT_VERSION, PARAM_IMAGE_LEN) => Some((
            ParamImage::from_bytes(image.try_into().ok()?),
            None,
            generation,
        )),
        (FORMAT_VERSION_V2, PARAM_IMAGE_LEN_V2) => {
            let v2 = ParamImageV2::from_bytes(image.try_into().ok()?);
            Some((v2.v1, Some(Box::new(v2)), generation))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_protocol::ParamId;

    #[test]
    fn round_trip_and_corruption() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let store = FlashStore::new(dir.path().join("flash.bin"));
        assert_eq!(store.boot(), BootImage::Empty);
        let mut image = ParamImage::factory(1670.7, 15.0);
        image
            .set(ParamId::MAG_BIAS_X, 12.5)
            .map_err(|e| format!("{e:?}"))?;
        store.write(&image, 3)?;
        assert_eq!(
            store.boot(),
            BootImage::Valid {
                image,
                v2: None,
                generation: 3
            }
        );
        let mut v2 = ParamImageV2::from_v1(image);
        v2.set(ParamId::TEMPERATURE_REFERENCE_C, 21.5)
            .map_err(|e| format!("{e:?}"))?;
        store.write_v2(&v2, 4)?;
        assert_eq!(
            store.boot(),
            BootImage::Valid {
                image,
                v2: Some(Box::new(v2)),
                generation: 4
            }
        );
        let mut bytes = std::fs::read(store.path())?;
        if let Some(b) = bytes.get_mut(40) {
            *b ^= 1;
        }
        std::fs::write(store.path(), &bytes)?;
        assert_eq!(store.boot(), BootImage::Corrupt);
        Ok(())
    }
}
