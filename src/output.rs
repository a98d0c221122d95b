//! Files rollscan writes and reads: PNG (8/16-bit grayscale, with resolution), NumPy `.npy`
//! arrays for ground truth; and atomic writes (PLY lives in [`crate::ply`]).
//!
//! Everything a scan produces goes into a [`StagingDir`], a hidden folder beside its final name
//! that is renamed into place only when complete, so a reader never sees a half-written scan and
//! a failed scan leaves nothing behind. Files are 0640 and folders 0750: fingerprints are
//! biometric data.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

pub const FILE_MODE: u32 = 0o640;
pub const DIR_MODE: u32 = 0o750;

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync, rename, fsync folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::other("no file name"))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(FILE_MODE)
            .open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        fs::rename(&tmp, path)?;
        File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Creates `dir` and its missing parents with mode 0750 (never wider, whatever the umask).
pub fn create_private_dir(dir: &Path) -> io::Result<()> {
    fs::DirBuilder::new()
        .recursive(true)
        .mode(DIR_MODE)
        .create(dir)
}

/// Removes what a killed rollscan left in `dir`: hidden staging folders
/// (`.NAME.partial-PID`) and temporary files (`.NAME.tmp-PID`) whose process is gone. A crash
/// must not leave partial biometric data behind. (A live pid is left alone even if it is not
/// rollscan's any more: deleting another process's work is worse than keeping a stale folder
/// until that pid ends.)
/// Returns how many it removed.
pub fn remove_stale_staging(dir: &Path) -> io::Result<usize> {
    let mut removed = 0;
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    for entry in rd {
        let entry = entry?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(pid) = stale_pid(name) else { continue };
        if pid == std::process::id() || process_alive(pid) {
            continue;
        }
        let path = entry.path();
        let r = if entry.file_type()?.is_dir() {
            fs::remove_dir_all(&path)
        } else {
            fs::remove_file(&path)
        };
        match r {
            Ok(()) => removed += 1,
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    Ok(removed)
}

/// The pid in a staging or temporary name `.NAME.partial-PID` / `.NAME.tmp-PID`.
fn stale_pid(name: &str) -> Option<u32> {
    if !name.starts_with('.') {
        return None;
    }
    let (_, pid) = name
        .rsplit_once(".partial-")
        .or_else(|| name.rsplit_once(".tmp-"))?;
    pid.parse().ok()
}

fn process_alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes stale staging in `dir` once per process (the first time a folder is staged there).
fn clean_once(dir: &Path) {
    use std::collections::HashSet;
    use std::sync::{Mutex, OnceLock};
    static CLEANED: OnceLock<Mutex<HashSet<PathBuf>>> = OnceLock::new();
    let key = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let first = CLEANED
        .get_or_init(Default::default)
        .lock()
        .map(|mut s| s.insert(key))
        .unwrap_or(false);
    if first {
        match remove_stale_staging(dir) {
            Ok(0) => {}
            Ok(n) => tracing::warn!(
                "{}: removed {n} staging folder(s) or temporary file(s) a killed rollscan left",
                dir.display()
            ),
            Err(e) => tracing::warn!("{}: cannot clean stale staging: {e}", dir.display()),
        }
    }
}

/// A folder filled under a hidden name and renamed to its final name by [`StagingDir::commit`];
/// dropped uncommitted, it is removed with everything in it.
pub struct StagingDir {
    staging: PathBuf,
    target: PathBuf,
    committed: bool,
    /// Each written file's fsync, running on its own thread while the next file is encoded
    /// (a scan's 26 MB cloud.ply takes 25–40 ms to reach the disk); [`StagingDir::commit`] waits
    /// for them all.
    syncs: std::sync::Mutex<Vec<(String, std::thread::JoinHandle<io::Result<()>>)>>,
}

impl StagingDir {
    /// Stages `target`, which must not exist yet. Its parent is created if needed.
    pub fn new(target: &Path) -> io::Result<StagingDir> {
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        create_private_dir(parent)?;
        clean_once(parent);
        if target.exists() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                format!("{} already exists", target.display()),
            ));
        }
        let name = target
            .file_name()
            .ok_or_else(|| io::Error::other("no folder name"))?;
        let staging = parent.join(format!(
            ".{}.partial-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        if staging.exists() {
            fs::remove_dir_all(&staging)?;
        }
        fs::DirBuilder::new().mode(DIR_MODE).create(&staging)?;
        Ok(StagingDir {
            staging,
            target: target.to_path_buf(),
            committed: false,
            syncs: std::sync::Mutex::new(Vec::new()),
        })
    }

    pub fn path(&self) -> &Path {
        &self.staging
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Writes one file (relative path; sub-folders are created) and starts its fsync, which
    /// [`StagingDir::commit`] waits for.
    pub fn write(&self, rel: &str, bytes: &[u8]) -> io::Result<()> {
        self.write_with(rel, |f| f.write_all(bytes))
    }

    /// [`StagingDir::write`] with the contents written by `fill` as it makes them.
    pub fn write_with(
        &self,
        rel: &str,
        fill: impl FnOnce(&mut File) -> io::Result<()>,
    ) -> io::Result<()> {
        // Only plain relative names: a device id or file name taken from a foreign file must not
        // write outside the folder.
        let p = Path::new(rel);
        if rel.is_empty()
            || p.components()
                .any(|c| !matches!(c, std::path::Component::Normal(_)))
        {
            return Err(io::Error::other(format!(
                "{rel:?} is not a plain relative path inside the folder"
            )));
        }
        let path = self.staging.join(rel);
        if let Some(p) = path.parent() {
            fs::DirBuilder::new()
                .recursive(true)
                .mode(DIR_MODE)
                .create(p)?;
        }
        let mut f = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(FILE_MODE)
            .open(&path)?;
        fill(&mut f)?;
        let sync = std::thread::Builder::new()
            .name("rollscan-fsync".into())
            .spawn(move || f.sync_all());
        match sync {
            Ok(h) => self.syncs.lock().unwrap().push((rel.to_string(), h)),
            // No thread to be had: sync here (the file closed with the closure that was not
            // run; fsync through a new descriptor flushes the same file).
            Err(_) => File::open(&path)?.sync_all()?,
        }
        Ok(())
    }

    /// Waits for every written file's fsync; the first failure is the error, naming its file.
    fn wait_for_syncs(&self) -> io::Result<()> {
        let syncs = std::mem::take(&mut *self.syncs.lock().unwrap());
        let mut first = Ok(());
        for (rel, h) in syncs {
            let r = h
                .join()
                .unwrap_or_else(|_| Err(io::Error::other("the fsync thread panicked")));
            if let (Err(e), true) = (r, first.is_ok()) {
                first = Err(io::Error::new(e.kind(), format!("fsync of {rel}: {e}")));
            }
        }
        first
    }

    /// Waits for the files to reach the disk, then renames the staged folder to its target.
    pub fn commit(mut self) -> io::Result<PathBuf> {
        self.wait_for_syncs()?;
        File::open(&self.staging)?.sync_all()?;
        fs::rename(&self.staging, &self.target)?;
        if let Some(p) = self.target.parent() {
            File::open(if p.as_os_str().is_empty() {
                Path::new(".")
            } else {
                p
            })?
            .sync_all()?;
        }
        self.committed = true;
        Ok(self.target.clone())
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        let _ = self.wait_for_syncs();
        if !self.committed {
            let _ = fs::remove_dir_all(&self.staging);
        }
    }
}

/// Encodes 8-bit grayscale as PNG, with its resolution (pHYs) when `ppi` is given.
pub fn png_gray8(width: u32, height: u32, data: &[u8], ppi: Option<f64>) -> Vec<u8> {
    encode_png(
        width,
        height,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        data,
        ppi,
    )
}

/// Encodes 8-bit RGB as PNG, with its resolution when `ppi` is given.
pub fn png_rgb8(width: u32, height: u32, rgb: &[u8], ppi: Option<f64>) -> Vec<u8> {
    encode_png(
        width,
        height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        rgb,
        ppi,
    )
}

/// Encodes 16-bit grayscale as PNG (samples are stored big-endian, as PNG requires).
pub fn png_gray16(width: u32, height: u32, data: &[u16]) -> Vec<u8> {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
    encode_png(
        width,
        height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
        None,
    )
}

fn encode_png(
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
    ppi: Option<f64>,
) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.set_compression(png::Compression::Fast);
        if let Some(ppi) = ppi {
            let ppm = (ppi / 0.0254).round() as u32;
            enc.set_pixel_dims(Some(png::PixelDimensions {
                xppu: ppm,
                yppu: ppm,
                unit: png::Unit::Meter,
            }));
        }
        // Writing into a Vec cannot fail for a well-formed header and a buffer of the right size.
        let mut w = enc.write_header().expect("PNG header");
        w.write_image_data(data)
            .expect("PNG data of the declared size");
    }
    out
}

/// A decoded grayscale PNG.
#[derive(Debug)]
pub struct GrayPng {
    pub width: u32,
    pub height: u32,
    pub bit_depth: u8,
    /// Samples; 8-bit images widen to u16 only in `samples16`.
    pub samples8: Vec<u8>,
    pub samples16: Vec<u16>,
    /// Pixels per metre, if the file says.
    pub pixels_per_metre: Option<u32>,
}

/// Decodes an 8- or 16-bit grayscale PNG; anything else is an error that says what it is.
pub fn read_gray_png(bytes: &[u8]) -> Result<GrayPng, String> {
    read_gray_png_as(bytes, None)
}

/// [`read_gray_png`] of an image that must be `expect` = (width, height): a header that says
/// otherwise, or a size over the limits (`crate::limits`), is refused before any pixel buffer is
/// allocated or any pixel decoded.
pub fn read_gray_png_as(bytes: &[u8], expect: Option<(u32, u32)>) -> Result<GrayPng, String> {
    let mut dec = png::Decoder::new(io::Cursor::new(bytes));
    // The decoder's own allocation cap, in case its header checks and ours ever disagree.
    dec.set_limits(png::Limits {
        bytes: (2 * crate::limits::MAX_IMAGE_PIXELS) as usize,
    });
    let mut reader = dec
        .read_info()
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    if let Some((w, h)) = expect
        && (w, h) != (width, height)
    {
        return Err(format!("{width}×{height} pixels, expected {w}×{h}"));
    }
    crate::limits::check_image_size(width as u64, height as u64)?;
    let pixels_per_metre = info
        .pixel_dims
        .filter(|d| d.unit == png::Unit::Meter)
        .map(|d| d.xppu);
    if info.color_type != png::ColorType::Grayscale {
        return Err(format!(
            "colour type {:?}, expected grayscale",
            info.color_type
        ));
    }
    let bit_depth = match info.bit_depth {
        png::BitDepth::Eight => 8,
        png::BitDepth::Sixteen => 16,
        other => return Err(format!("bit depth {other:?}, expected 8 or 16")),
    };
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "image too large".to_string())?;
    let mut buf = vec![0u8; size];
    reader
        .next_frame(&mut buf)
        .map_err(|e| format!("corrupt PNG data: {e}"))?;
    let (samples8, samples16) = if bit_depth == 8 {
        (buf, Vec::new())
    } else {
        (
            Vec::new(),
            buf.chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect(),
        )
    };
    Ok(GrayPng {
        width,
        height,
        bit_depth,
        samples8,
        samples16,
        pixels_per_metre,
    })
}

/// Element types of the `.npy` files rollscan writes and reads.
pub trait NpyElement: Copy {
    const DESCR: &'static str;
    fn put(self, out: &mut Vec<u8>);
    fn get(b: &[u8]) -> Self;
    const SIZE: usize;
}
impl NpyElement for f32 {
    const DESCR: &'static str = "<f4";
    const SIZE: usize = 4;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn get(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
}
impl NpyElement for u8 {
    const DESCR: &'static str = "|u1";
    const SIZE: usize = 1;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self);
    }
    fn get(b: &[u8]) -> Self {
        b[0]
    }
}

/// Encodes a C-ordered array as NumPy `.npy` (format 1.0).
pub fn npy_bytes<T: NpyElement>(shape: &[usize], data: impl IntoIterator<Item = T>) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
        T::DESCR,
        shape_txt
    );
    // Magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        v.put(&mut out);
    }
    out
}

/// Decodes a `.npy` written by [`npy_bytes`]: checks type and shape, returns the elements.
pub fn read_npy<T: NpyElement>(bytes: &[u8], shape: &[usize]) -> Result<Vec<T>, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file".into());
    }
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = bytes
        .get(10..10 + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or("truncated .npy header")?;
    if !header.contains(&format!("'descr': '{}'", T::DESCR))
        || header.contains("'fortran_order': True")
    {
        return Err(format!(
            "expected a C-ordered {} array, header says {}",
            T::DESCR,
            header.trim()
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let want = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    if !header.contains(&format!("'shape': {want}")) {
        return Err(format!(
            "expected shape {want}, header says {}",
            header.trim()
        ));
    }
    let n: usize = shape.iter().product();
    let body = &bytes[10 + hlen..];
    if body.len() != n * T::SIZE {
        return Err(format!(
            "{} data bytes, expected {}",
            body.len(),
            n * T::SIZE
        ));
    }
    Ok(body.chunks_exact(T::SIZE).map(T::get).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_with_resolution() {
        let data: Vec<u8> = (0..12u8).collect();
        let bytes = png_gray8(4, 3, &data, Some(500.0));
        let img = read_gray_png(&bytes).unwrap();
        assert_eq!((img.width, img.height, img.bit_depth), (4, 3, 8));
        assert_eq!(img.samples8, data);
        // 500 ppi = 19,685 pixels per metre.
        assert_eq!(img.pixels_per_metre, Some(19_685));
        let d16: Vec<u16> = vec![0, 1, 65535, 300];
        let img = read_gray_png(&png_gray16(2, 2, &d16)).unwrap();
        assert_eq!((img.bit_depth, img.samples16.clone()), (16, d16));
    }

    #[test]
    fn corrupt_png_is_an_error() {
        let mut bytes = png_gray8(4, 3, &[7; 12], None);
        let n = bytes.len();
        bytes.truncate(n - 20);
        assert!(read_gray_png(&bytes).is_err());
        assert!(
            read_gray_png(b"not a png")
                .unwrap_err()
                .contains("not a readable PNG")
        );
    }

    #[test]
    fn npy_round_trips_and_checks_shape() {
        let v = [1.0f32, -2.5, 3.25, f32::NAN, 0.0, 6.0];
        let b = npy_bytes(&[2, 3], v);
        assert_eq!((10 + u16::from_le_bytes([b[8], b[9]]) as usize) % 64, 0);
        let back: Vec<f32> = read_npy(&b, &[2, 3]).unwrap();
        assert_eq!(back[2], 3.25);
        assert!(back[3].is_nan());
        assert!(read_npy::<f32>(&b, &[3, 2]).is_err());
        assert!(read_npy::<u8>(&b, &[2, 3]).is_err());
    }

    #[test]
    fn staging_dir_vanishes_unless_committed() {
        let root = std::env::temp_dir().join(format!("rollscan-stage-{}", std::process::id()));
        let target = root.join("scan-1");
        {
            let s = StagingDir::new(&target).unwrap();
            s.write("a/b.txt", b"x").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(fs::read_dir(&root).unwrap().count(), 0);
        let s = StagingDir::new(&target).unwrap();
        s.write("b.txt", b"y").unwrap();
        // Names from foreign files cannot leave the folder.
        for bad in ["../escape.txt", "/tmp/abs.txt", "a/../../x", ""] {
            assert!(s.write(bad, b"z").is_err(), "{bad:?} was written");
        }
        assert!(!root.join("escape.txt").exists());
        s.commit().unwrap();
        assert_eq!(fs::read(target.join("b.txt")).unwrap(), b"y");
        use std::os::unix::fs::PermissionsExt;
        let mode = fs::metadata(target.join("b.txt"))
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode & !FILE_MODE, 0, "mode {mode:o}");
        fs::remove_dir_all(&root).unwrap();
    }
}
