//! COLMAP sparse models: reading `cameras`, `images` and `points3D` in the text (`.txt`) and
//! binary (`.bin`) formats of COLMAP's `src/colmap/scene/reconstruction_io.cc`, and writing the
//! text format that COLMAP and pycolmap open. Rig and frame files of COLMAP ≥ 3.12 are not
//! needed for a map (every image here has its own pose) and are ignored on import.
//!
//! Owns: the COLMAP formats. Never: descriptors or the evsbox file layout.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::model::{
    model_by_id, model_by_name, Camera, Image, Observation, Point, StaticMap, TrackElement,
};

/// COLMAP's invalid point id in binary files.
const INVALID_POINT3D: u64 = u64::MAX;

/// Why a COLMAP model could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ColmapError {
    /// The directory has neither format.
    #[error(
        "{0}: no COLMAP model (expected cameras.txt, images.txt, points3D.txt or the .bin files)"
    )]
    NoModel(PathBuf),
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A text line does not parse.
    #[error("{path}:{line}: {message}")]
    Text {
        /// File.
        path: PathBuf,
        /// Line, 1-based.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A binary file is truncated or inconsistent.
    #[error("{path}: {message}")]
    Binary {
        /// File.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The files disagree (an image's camera or a track's image is missing).
    #[error("inconsistent model: {0}")]
    Inconsistent(String),
}

fn read(path: &Path) -> Result<Vec<u8>, ColmapError> {
    std::fs::read(path).map_err(|source| ColmapError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads the model in `dir` (text preferred when both are present).
pub fn read_model(dir: &Path) -> Result<StaticMap, ColmapError> {
    let map = if dir.join("cameras.txt").is_file() {
        read_text(dir)?
    } else if dir.join("cameras.bin").is_file() {
        read_binary(dir)?
    } else {
        return Err(ColmapError::NoModel(dir.to_path_buf()));
    };
    check_consistency(&map)?;
    Ok(map)
}

fn check_consistency(map: &StaticMap) -> Result<(), ColmapError> {
    use std::collections::HashMap;
    let cameras: std::collections::HashSet<u32> = map.cameras.iter().map(|c| c.id).collect();
    let images: HashMap<u32, usize> = map
        .images
        .iter()
        .map(|im| (im.id, im.observations.len()))
        .collect();
    for im in &map.images {
        if !cameras.contains(&im.camera_id) {
            return Err(ColmapError::Inconsistent(format!(
                "image {} uses camera {}, which is not in cameras",
                im.id, im.camera_id
            )));
        }
    }
    for p in &map.points {
        for t in &p.track {
            match images.get(&t.image_id) {
                Some(&n) if (t.point2d_idx as usize) < n => {}
                Some(_) => {
                    return Err(ColmapError::Inconsistent(format!(
                        "point {} refers to observation {} of image {}, which has fewer",
                        p.id, t.point2d_idx, t.image_id
                    )))
                }
                None => {
                    return Err(ColmapError::Inconsistent(format!(
                        "point {} is seen by image {}, which is not in images",
                        p.id, t.image_id
                    )))
                }
            }
        }
    }
    Ok(())
}

struct Lines<'a> {
    path: &'a Path,
    iter: std::iter::Enumerate<std::str::Lines<'a>>,
}

impl<'a> Lines<'a> {
    /// Next line that is not a comment or blank: (1-based number, fields).
    fn next_data(&mut self) -> Option<(usize, Vec<&'a str>)> {
        for (n, line) in self.iter.by_ref() {
            let t = line.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            return Some((n + 1, t.split_whitespace().collect()));
        }
        None
    }

    /// Next line whatever it holds (the points2D line of an image may be empty).
    fn next_raw(&mut self) -> Option<(usize, Vec<&'a str>)> {
        self.iter
            .next()
            .map(|(n, line)| (n + 1, line.split_whitespace().collect()))
    }

    fn error(&self, line: usize, message: impl Into<String>) -> ColmapError {
        ColmapError::Text {
            path: self.path.to_path_buf(),
            line,
            message: message.into(),
        }
    }
}

fn field<T: std::str::FromStr>(
    lines: &Lines<'_>,
    line: usize,
    fields: &[&str],
    i: usize,
    what: &str,
) -> Result<T, ColmapError> {
    let s = fields
        .get(i)
        .ok_or_else(|| lines.error(line, format!("missing {what}")))?;
    s.parse()
        .map_err(|_| lines.error(line, format!("{what} `{s}` does not parse")))
}

/// The cameras of a COLMAP `cameras.txt` (every line checked against its model).
pub fn read_cameras_text(path: &Path) -> Result<Vec<Camera>, ColmapError> {
    let text = String::from_utf8_lossy(&read(path)?).into_owned();
    let mut lines = Lines {
        path,
        iter: text.lines().enumerate(),
    };
    let mut cameras = Vec::new();
    while let Some((n, f)) = lines.next_data() {
        let model_name = *f.get(1).ok_or_else(|| lines.error(n, "missing MODEL"))?;
        let model = model_by_name(model_name)
            .ok_or_else(|| lines.error(n, format!("unknown camera model `{model_name}`")))?;
        if f.len() != 4 + model.params {
            return Err(lines.error(
                n,
                format!(
                    "{} takes {} parameters, the line has {}",
                    model.name,
                    model.params,
                    f.len().saturating_sub(4)
                ),
            ));
        }
        let mut params = Vec::with_capacity(model.params);
        for i in 0..model.params {
            params.push(field(&lines, n, &f, 4 + i, "parameter")?);
        }
        cameras.push(Camera {
            id: field(&lines, n, &f, 0, "CAMERA_ID")?,
            model,
            width: field(&lines, n, &f, 2, "WIDTH")?,
            height: field(&lines, n, &f, 3, "HEIGHT")?,
            params,
        });
    }
    Ok(cameras)
}

fn read_text(dir: &Path) -> Result<StaticMap, ColmapError> {
    let mut map = StaticMap::empty();
    map.cameras = read_cameras_text(&dir.join("cameras.txt"))?;

    let path = dir.join("images.txt");
    let text = String::from_utf8_lossy(&read(&path)?).into_owned();
    let mut lines = Lines {
        path: &path,
        iter: text.lines().enumerate(),
    };
    while let Some((n, f)) = lines.next_data() {
        if f.len() < 10 {
            return Err(lines.error(n, "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"));
        }
        let mut qvec = [0.0; 4];
        let mut tvec = [0.0; 3];
        for (k, q) in qvec.iter_mut().enumerate() {
            *q = field(&lines, n, &f, 1 + k, "quaternion")?;
        }
        for (k, t) in tvec.iter_mut().enumerate() {
            *t = field(&lines, n, &f, 5 + k, "translation")?;
        }
        let (n2, points) = lines
            .next_raw()
            .ok_or_else(|| lines.error(n, "missing the POINTS2D line"))?;
        if points.len() % 3 != 0 {
            return Err(lines.error(n2, "POINTS2D must be triplets X Y POINT3D_ID"));
        }
        let mut observations = Vec::with_capacity(points.len() / 3);
        for triple in 0..points.len() / 3 {
            let id: i64 = field(&lines, n2, &points, 3 * triple + 2, "POINT3D_ID")?;
            observations.push(Observation {
                x: field(&lines, n2, &points, 3 * triple, "X")?,
                y: field(&lines, n2, &points, 3 * triple + 1, "Y")?,
                point3d_id: (id >= 0).then_some(id as u64),
            });
        }
        map.images.push(Image {
            id: field(&lines, n, &f, 0, "IMAGE_ID")?,
            qvec,
            tvec,
            camera_id: field(&lines, n, &f, 8, "CAMERA_ID")?,
            // Names may contain spaces: everything after CAMERA_ID.
            name: f[9..].join(" "),
            observations,
        });
    }

    let path = dir.join("points3D.txt");
    let text = String::from_utf8_lossy(&read(&path)?).into_owned();
    let mut lines = Lines {
        path: &path,
        iter: text.lines().enumerate(),
    };
    while let Some((n, f)) = lines.next_data() {
        if f.len() < 8 || (f.len() - 8) % 2 != 0 {
            return Err(lines.error(
                n,
                "expected POINT3D_ID X Y Z R G B ERROR then IMAGE_ID POINT2D_IDX pairs",
            ));
        }
        let mut track = Vec::with_capacity((f.len() - 8) / 2);
        for k in 0..(f.len() - 8) / 2 {
            track.push(TrackElement {
                image_id: field(&lines, n, &f, 8 + 2 * k, "IMAGE_ID")?,
                point2d_idx: field(&lines, n, &f, 9 + 2 * k, "POINT2D_IDX")?,
            });
        }
        map.points.push(Point {
            id: field(&lines, n, &f, 0, "POINT3D_ID")?,
            xyz: [
                field(&lines, n, &f, 1, "X")?,
                field(&lines, n, &f, 2, "Y")?,
                field(&lines, n, &f, 3, "Z")?,
            ],
            rgb: [
                field(&lines, n, &f, 4, "R")?,
                field(&lines, n, &f, 5, "G")?,
                field(&lines, n, &f, 6, "B")?,
            ],
            error: field(&lines, n, &f, 7, "ERROR")?,
            track,
        });
    }
    Ok(map)
}

struct Reader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
}

fn open_binary(dir: &Path, name: &str) -> Result<(PathBuf, Vec<u8>), ColmapError> {
    let path = dir.join(name);
    let bytes = read(&path)?;
    Ok((path, bytes))
}

impl<'a> Reader<'a> {
    fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Self { path, bytes, at: 0 }
    }

    fn take(&mut self, n: usize) -> Result<&[u8], ColmapError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| ColmapError::Binary {
                path: self.path.to_path_buf(),
                message: format!("truncated at byte {}", self.at),
            })?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, ColmapError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, ColmapError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or([0; 4]),
        ))
    }

    fn i32(&mut self) -> Result<i32, ColmapError> {
        Ok(i32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or([0; 4]),
        ))
    }

    fn u64(&mut self) -> Result<u64, ColmapError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or([0; 8]),
        ))
    }

    fn f64(&mut self) -> Result<f64, ColmapError> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or([0; 8]),
        ))
    }

    /// A count, refused when it cannot fit in the rest of the file (a corrupt length).
    fn count(&mut self, min_item_bytes: usize) -> Result<usize, ColmapError> {
        let n = self.u64()?;
        let left = (self.bytes.len() - self.at) as u64;
        if n.saturating_mul(min_item_bytes as u64) > left {
            return Err(ColmapError::Binary {
                path: self.path.to_path_buf(),
                message: format!("count {n} at byte {} exceeds the file", self.at - 8),
            });
        }
        Ok(n as usize)
    }

    fn error(&self, message: String) -> ColmapError {
        ColmapError::Binary {
            path: self.path.to_path_buf(),
            message,
        }
    }
}

fn read_binary(dir: &Path) -> Result<StaticMap, ColmapError> {
    let mut map = StaticMap::empty();
    let (path, bytes) = open_binary(dir, "cameras.bin")?;
    let mut r = Reader::new(&path, &bytes);
    for _ in 0..r.count(24)? {
        let id = r.u32()?;
        let model_id = r.i32()?;
        let model = u32::try_from(model_id)
            .ok()
            .and_then(model_by_id)
            .ok_or_else(|| r.error(format!("camera {id}: unknown model id {model_id}")))?;
        let width = r.u64()?;
        let height = r.u64()?;
        let mut params = Vec::with_capacity(model.params);
        for _ in 0..model.params {
            params.push(r.f64()?);
        }
        map.cameras.push(Camera {
            id,
            model,
            width,
            height,
            params,
        });
    }
    let (path, bytes) = open_binary(dir, "images.bin")?;
    let mut r = Reader::new(&path, &bytes);
    for _ in 0..r.count(64)? {
        let id = r.u32()?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = r.f64()?;
        }
        let mut tvec = [0.0; 3];
        for t in &mut tvec {
            *t = r.f64()?;
        }
        let camera_id = r.u32()?;
        let mut name = Vec::new();
        loop {
            match r.u8()? {
                0 => break,
                c => name.push(c),
            }
        }
        let name = String::from_utf8(name)
            .map_err(|_| r.error(format!("image {id}: name is not UTF-8")))?;
        let n = r.count(24)?;
        let mut observations = Vec::with_capacity(n);
        for _ in 0..n {
            let x = r.f64()?;
            let y = r.f64()?;
            let pid = r.u64()?;
            observations.push(Observation {
                x,
                y,
                point3d_id: (pid != INVALID_POINT3D).then_some(pid),
            });
        }
        map.images.push(Image {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            observations,
        });
    }
    let (path, bytes) = open_binary(dir, "points3D.bin")?;
    let mut r = Reader::new(&path, &bytes);
    for _ in 0..r.count(43)? {
        let id = r.u64()?;
        let xyz = [r.f64()?, r.f64()?, r.f64()?];
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let n = r.count(8)?;
        let mut track = Vec::with_capacity(n);
        for _ in 0..n {
            track.push(TrackElement {
                image_id: r.u32()?,
                point2d_idx: r.u32()?,
            });
        }
        map.points.push(Point {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    Ok(map)
}

/// Writes `map` as a COLMAP text model into `dir` (created when missing), each file atomically.
pub fn write_text(map: &StaticMap, dir: &Path) -> Result<(), ColmapError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ColmapError::Io {
            path: path.clone(),
            source,
        }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    // `{}` of an f64 prints the shortest text that parses back to the same value: exact.
    let mut s = String::new();
    s.push_str("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    let _ = writeln!(s, "# Number of cameras: {}", map.cameras.len());
    for c in &map.cameras {
        let _ = write!(s, "{} {} {} {}", c.id, c.model.name, c.width, c.height);
        for p in &c.params {
            let _ = write!(s, " {p}");
        }
        s.push('\n');
    }
    write_file(&dir.join("cameras.txt"), &s)?;

    let mut s = String::new();
    s.push_str("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    let _ = writeln!(s, "# Number of images: {}", map.images.len());
    for im in &map.images {
        let [qw, qx, qy, qz] = im.qvec;
        let [tx, ty, tz] = im.tvec;
        let _ = writeln!(
            s,
            "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}",
            im.id, im.camera_id, im.name
        );
        let mut first = true;
        for o in &im.observations {
            if !first {
                s.push(' ');
            }
            first = false;
            let id = o.point3d_id.map(|i| i as i64).unwrap_or(-1);
            let _ = write!(s, "{} {} {id}", o.x, o.y);
        }
        s.push('\n');
    }
    write_file(&dir.join("images.txt"), &s)?;

    let mut s = String::new();
    s.push_str("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    let _ = writeln!(s, "# Number of points: {}", map.points.len());
    for p in &map.points {
        let [x, y, z] = p.xyz;
        let [r, g, b] = p.rgb;
        let _ = write!(s, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error);
        for t in &p.track {
            let _ = write!(s, " {} {}", t.image_id, t.point2d_idx);
        }
        s.push('\n');
    }
    write_file(&dir.join("points3D.txt"), &s)
}

fn write_file(path: &Path, text: &str) -> Result<(), ColmapError> {
    evsbox_dataset::durable::write_atomic(path, text.as_bytes()).map_err(|source| ColmapError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_model_round_trips_with_names_containing_spaces() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("cameras.txt"),
            "# c\n1 PINHOLE 640 480 500 500.5 320 240\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("images.txt"),
            "# i\n1 0.7071067811865476 0 0.7071067811865476 0 1 2 3 1 my image.png\n10.5 20.25 7 30 40 -1\n2 1 0 0 0 0 0 0 1 b.png\n\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("points3D.txt"),
            "7 1 2 3 255 128 0 0.25 1 0\n",
        )
        .unwrap();
        let map = read_model(dir.path()).unwrap();
        assert_eq!(map.images[0].name, "my image.png");
        assert_eq!(map.images[0].observations[1].point3d_id, None);
        assert!(map.images[1].observations.is_empty());
        let out = dir.path().join("out");
        write_text(&map, &out).unwrap();
        assert_eq!(read_model(&out).unwrap(), map);
    }

    #[test]
    fn errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("cameras.txt"),
            "1 PINHOLE 640 480 500 500\n",
        )
        .unwrap();
        std::fs::write(dir.path().join("images.txt"), "").unwrap();
        std::fs::write(dir.path().join("points3D.txt"), "").unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("cameras.txt:1") && e.contains("takes 4 parameters"),
            "{e}"
        );
        std::fs::write(
            dir.path().join("cameras.txt"),
            "1 PINHOLE 640 480 500 500 320 240\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("points3D.txt"),
            "7 1 2 3 255 128 0 0.25 5 0\n",
        )
        .unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(e.contains("image 5, which is not in images"), "{e}");
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            read_model(empty.path()),
            Err(ColmapError::NoModel(_))
        ));
    }

    #[test]
    fn truncated_binary_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut cameras = 1u64.to_le_bytes().to_vec();
        cameras.extend(1u32.to_le_bytes());
        cameras.extend(1i32.to_le_bytes());
        cameras.extend(640u64.to_le_bytes());
        cameras.extend(480u64.to_le_bytes()); // the PINHOLE parameters are missing
        std::fs::write(dir.path().join("cameras.bin"), cameras).unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(e.contains("cameras.bin") && e.contains("truncated"), "{e}");
        std::fs::write(dir.path().join("cameras.bin"), u64::MAX.to_le_bytes()).unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(e.contains("exceeds the file"), "{e}");
    }
}
