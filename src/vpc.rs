//! Virtual point clouds: the `.vpc` files QGIS and `pdal_wrench build_vpc` write (a
//! STAC ItemCollection in JSON: a `FeatureCollection` whose features are STAC items,
//! one per tile, each with a `data` asset whose `href` names the tile and a `pc:count`
//! property). A `.vpc` given as an input stands for its tiles, in feature order; with
//! `-o DIR` a `.vpc` over the outputs is written beside them.

use pointsieve_core::{Error, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// One tile of a virtual point cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    /// The `href` as written in the file.
    pub href: String,
    /// The tile's path: a relative `href` resolved against the `.vpc`'s folder.
    pub path: PathBuf,
    /// `pc:count` as listed (if any).
    pub count: Option<u64>,
}

/// A parsed `.vpc` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Vpc {
    /// The `.vpc` file.
    pub path: PathBuf,
    /// Its JSON, kept whole so the written `.vpc` has the same structure.
    pub json: Value,
    /// Its tiles, in feature order.
    pub tiles: Vec<Tile>,
}

/// True if `p` names a virtual point cloud (by its extension, `.vpc`).
pub fn is_vpc(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("vpc"))
}

/// The data asset of a STAC item: the asset named `data`, else the first whose roles
/// include `data`, else the first asset (as `pdal_wrench` reads it).
fn data_asset(assets: &serde_json::Map<String, Value>) -> Option<(&String, &Value)> {
    if let Some(a) = assets.get_key_value("data") {
        return Some(a);
    }
    let has_data_role = |a: &Value| {
        a.get("roles")
            .and_then(Value::as_array)
            .is_some_and(|r| r.iter().any(|x| x == "data"))
    };
    assets
        .iter()
        .find(|(_, a)| has_data_role(a))
        .or_else(|| assets.iter().next())
}

impl Vpc {
    /// Reads and checks a `.vpc`: every feature needs a data asset with a local `href`
    /// (remote URLs are refused). Tiles are not opened here.
    pub fn read(path: &Path) -> Result<Vpc> {
        let bad = |m: String| Error::bad(path, m);
        let text = std::fs::read(path).map_err(|e| bad(format!("cannot open: {e}")))?;
        // Editors on Windows start UTF-8 with a byte-order mark, which JSON does not allow.
        let text = text.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(&text);
        let json: Value = serde_json::from_slice(text)
            .map_err(|e| bad(format!("not a virtual point cloud (invalid JSON: {e})")))?;
        if json.get("type").and_then(Value::as_str) != Some("FeatureCollection") {
            return Err(bad(
                "not a virtual point cloud: expected a STAC FeatureCollection (\"type\": \"FeatureCollection\")".into(),
            ));
        }
        let features = json
            .get("features")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("virtual point cloud without a \"features\" array".into()))?;
        if features.is_empty() {
            return Err(bad("virtual point cloud lists no tiles".into()));
        }
        let folder = crate::plan::parent_of(path);
        let mut tiles = Vec::with_capacity(features.len());
        for (i, f) in features.iter().enumerate() {
            let at = |m: &str| bad(format!("feature {i}: {m}"));
            if f.get("type").and_then(Value::as_str) != Some("Feature") {
                return Err(at("not a STAC item (\"type\": \"Feature\")"));
            }
            let assets = f
                .get("assets")
                .and_then(Value::as_object)
                .ok_or_else(|| at("no \"assets\""))?;
            let (_, asset) = data_asset(assets).ok_or_else(|| at("no data asset"))?;
            let href = asset
                .get("href")
                .and_then(Value::as_str)
                .ok_or_else(|| at("the data asset has no \"href\""))?
                .to_string();
            let local = local_href(&href).ok_or_else(|| {
                at(&format!(
                    "remote tile {href}: only local files are read (download it first)"
                ))
            })?;
            let p = Path::new(&local);
            let tile_path = if p.is_absolute() {
                p.to_path_buf()
            } else {
                folder.join(p.strip_prefix("./").unwrap_or(p))
            };
            if is_vpc(&tile_path) {
                return Err(at(&format!(
                    "{href} is itself a virtual point cloud; nested .vpc files are not read"
                )));
            }
            let count = f
                .get("properties")
                .and_then(|p| p.get("pc:count"))
                .and_then(Value::as_u64);
            tiles.push(Tile {
                href,
                path: tile_path,
                count,
            });
        }
        Ok(Vpc {
            path: path.to_path_buf(),
            json,
            tiles,
        })
    }

    /// The CRS the file declares for its tiles: `proj:epsg` or the name in
    /// `proj:wkt2` of the first feature that has one ("mixed" if features differ).
    pub fn crs(&self) -> Option<String> {
        let of = |f: &Value| -> Option<String> {
            let p = f.get("properties")?;
            if let Some(e) = p.get("proj:epsg").and_then(Value::as_u64) {
                return Some(format!("EPSG:{e}"));
            }
            let w = p.get("proj:wkt2").and_then(Value::as_str)?;
            if w.is_empty() {
                return None;
            }
            Some(match w.split('"').nth(1) {
                Some(n) => format!("{n} (WKT)"),
                None => "WKT".into(),
            })
        };
        let all: Vec<String> = self
            .json
            .get("features")
            .and_then(Value::as_array)
            .map(|fs| fs.iter().filter_map(of).collect())
            .unwrap_or_default();
        let first = all.first()?.clone();
        if all.iter().all(|c| *c == first) {
            Some(first)
        } else {
            Some(format!("mixed ({} different)", {
                let mut u = all.clone();
                u.sort();
                u.dedup();
                u.len()
            }))
        }
    }

    /// The same collection over the outputs: feature `i`'s data asset points to
    /// `outputs[i]` (by its file name: the written `.vpc` lies in the outputs' folder)
    /// and its `pc:count` is the points written. The asset's `file:size` and
    /// `file:checksum` (which describe the input file) are dropped; everything else is
    /// kept as it was.
    pub fn over_outputs(&self, outputs: &[(PathBuf, u64)]) -> Result<Value> {
        let mut json = self.json.clone();
        let features = json
            .get_mut("features")
            .and_then(Value::as_array_mut)
            .ok_or_else(|| Error::Internal("vpc lost its features".into()))?;
        if features.len() != outputs.len() {
            return Err(Error::Internal(format!(
                "{} features, {} outputs",
                features.len(),
                outputs.len()
            )));
        }
        for (f, (out, points)) in features.iter_mut().zip(outputs) {
            if let Some(assets) = f.get_mut("assets").and_then(Value::as_object_mut) {
                let key = data_asset(assets).map(|(k, _)| k.clone());
                if let Some(a) = key
                    .and_then(|k| assets.get_mut(&k))
                    .and_then(Value::as_object_mut)
                {
                    a.insert("href".into(), Value::String(format!("./{}", encode(out))));
                    a.remove("file:size");
                    a.remove("file:checksum");
                }
            }
            if let Some(p) = f.get_mut("properties").and_then(Value::as_object_mut) {
                p.insert("pc:count".into(), Value::from(*points));
            }
        }
        Ok(json)
    }
}

/// The local path an `href` names, or `None` for a remote one. An href is a URI
/// reference: `file:` URIs (`file:///p`, `file://localhost/p`, `file:/p`, any case) give
/// their path, and `%XX` escapes are decoded (`a%20b.laz` is `a b.laz`); other schemes
/// (`https://`, `s3://`) are remote.
fn local_href(href: &str) -> Option<std::ffi::OsString> {
    let lower = href.to_ascii_lowercase();
    let path = if lower.starts_with("file://localhost/") {
        &href["file://localhost".len()..]
    } else if lower.starts_with("file://") {
        &href["file://".len()..]
    } else if lower.starts_with("file:/") {
        &href["file:".len()..]
    } else {
        href
    };
    if path.contains("://") {
        return None;
    }
    Some(percent_decode(path))
}

/// `%XX` escapes decoded to their bytes (a `%` not followed by two hex digits stays).
fn percent_decode(s: &str) -> std::ffi::OsString {
    use std::os::unix::ffi::OsStringExt;
    let b = s.as_bytes();
    let hex = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%'
            && let (Some(h), Some(l)) = (
                b.get(i + 1).and_then(|&c| hex(c)),
                b.get(i + 2).and_then(|&c| hex(c)),
            )
        {
            out.push(h << 4 | l);
            i += 3;
            continue;
        }
        out.push(b[i]);
        i += 1;
    }
    std::ffi::OsString::from_vec(out)
}

/// A file name as a relative URI reference: bytes outside RFC 3986's unreserved set
/// (and `/`, which a file name has none of) percent-encoded, so that a space or a
/// non-UTF-8 byte reads back as the same name.
fn encode(out: &Path) -> String {
    use std::os::unix::ffi::OsStrExt;
    let name = out.file_name().map(|n| n.as_bytes()).unwrap_or_default();
    let mut s = String::with_capacity(name.len());
    for &c in name {
        if c.is_ascii_alphanumeric() || b"-._~".contains(&c) {
            s.push(c as char);
        } else {
            s.push_str(&format!("%{c:02X}"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_hrefs_and_counts() {
        let d = std::env::temp_dir().join(format!("ps-vpc-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let v = d.join("a.vpc");
        std::fs::write(
            &v,
            r#"{"type":"FeatureCollection","features":[
              {"type":"Feature","stac_version":"1.0.0","properties":{"pc:count":5,"proj:epsg":2992},
               "assets":{"data":{"href":"./t1.laz","roles":["data"]}}},
              {"type":"Feature","stac_version":"1.0.0","properties":{"pc:count":7,"proj:epsg":2992},
               "assets":{"other":{"href":"sub/t2.las","roles":["data"]}}}]}"#,
        )
        .unwrap();
        let vpc = Vpc::read(&v).unwrap();
        assert_eq!(vpc.tiles[0].path, d.join("t1.laz"));
        assert_eq!(vpc.tiles[1].path, d.join("sub/t2.las"));
        assert_eq!(vpc.tiles[1].count, Some(7));
        assert_eq!(vpc.crs().as_deref(), Some("EPSG:2992"));
        let out = vpc
            .over_outputs(&[
                (PathBuf::from("o/t1.laz"), 4),
                (PathBuf::from("o/t2.las"), 6),
            ])
            .unwrap();
        assert_eq!(out["features"][1]["assets"]["other"]["href"], "./t2.las");
        assert_eq!(out["features"][0]["properties"]["pc:count"], 4);
        std::fs::remove_dir_all(d).unwrap();
    }

    /// Regression: hrefs in URI form were taken literally, and written ones unencoded.
    #[test]
    fn hrefs_are_uri_references() {
        let l = |h: &str| local_href(h).map(|p| p.into_string().unwrap());
        assert_eq!(l("a%20b.laz").as_deref(), Some("a b.laz"));
        assert_eq!(l("file:///d/t.laz").as_deref(), Some("/d/t.laz"));
        assert_eq!(l("FILE:///d/t.laz").as_deref(), Some("/d/t.laz"));
        assert_eq!(
            l("file://localhost/d/t%25.laz").as_deref(),
            Some("/d/t%.laz")
        );
        assert_eq!(l("file:/d/t.laz").as_deref(), Some("/d/t.laz"));
        assert_eq!(l("100%.laz").as_deref(), Some("100%.laz"));
        assert_eq!(l("https://x/t.laz"), None);
        assert_eq!(l("S3://b/t.laz"), None);
        assert_eq!(encode(Path::new("o/a b%.laz")), "a%20b%25.laz");
        use std::os::unix::ffi::OsStrExt;
        let odd = Path::new(std::ffi::OsStr::from_bytes(b"o/t\xFF.laz"));
        assert_eq!(encode(odd), "t%FF.laz");
        assert_eq!(
            local_href(&format!("./{}", encode(odd))).unwrap(),
            std::ffi::OsStr::from_bytes(b"./t\xFF.laz")
        );
    }

    /// Regression: a `.vpc` starting with a UTF-8 byte-order mark was "invalid JSON".
    #[test]
    fn a_byte_order_mark_is_skipped() {
        let d = std::env::temp_dir().join(format!("ps-vpc-bom-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let v = d.join("a.vpc");
        let mut text = b"\xEF\xBB\xBF".to_vec();
        text.extend_from_slice(
            br#"{"type":"FeatureCollection","features":[{"type":"Feature","assets":{"data":{"href":"t.laz"}}}]}"#,
        );
        std::fs::write(&v, text).unwrap();
        assert_eq!(Vpc::read(&v).unwrap().tiles[0].path, d.join("t.laz"));
        std::fs::remove_dir_all(d).unwrap();
    }
}
