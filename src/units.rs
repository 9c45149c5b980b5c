//! The linear unit of a cloud's coordinates, read from its CRS: what the per-stage lines,
//! the report and the removal map's scale bar call a length. Lidar is in metres or in
//! (US survey) feet; a cloud without a CRS is in "coordinate units".

use pointsieve_io::Source;
use pointsieve_io::las::LasInput;

/// The linear unit of the horizontal coordinates.
#[derive(Debug, Clone, PartialEq)]
pub enum LinearUnit {
    /// The metre (or a unit within 1e-6 of it).
    Metre,
    /// The international foot (0.3048 m).
    Foot,
    /// The US survey foot (1200/3937 m).
    UsSurveyFoot,
    /// Another linear unit: its name and its length in metres.
    Other(String, f64),
    /// No CRS, or one that does not say.
    Unknown,
}

impl LinearUnit {
    /// The unit of a LAS input: its WKT's first linear unit (the horizontal CRS's), else
    /// the GeoTIFF keys' ProjLinearUnitsGeoKey.
    pub fn of_las(input: &LasInput) -> LinearUnit {
        use pointsieve_io::crs::{GEOKEYS, WKT, projection};
        if let Some(v) = projection(input, WKT) {
            return from_wkt(&String::from_utf8_lossy(v.payload()));
        }
        projection(input, GEOKEYS).map_or(LinearUnit::Unknown, |v| from_geokeys(v.payload()))
    }

    /// The unit of a cloud of several inputs: theirs when every input with a CRS agrees
    /// (PLY inputs have none and do not count), else unknown.
    pub fn of_inputs(inputs: &[Source]) -> LinearUnit {
        let mut units = inputs.iter().filter_map(|s| match s {
            Source::Las(l) => Some(LinearUnit::of_las(l)),
            _ => None,
        });
        let Some(first) = units.next() else {
            return LinearUnit::Unknown;
        };
        if units.all(|u| u == first) {
            first
        } else {
            LinearUnit::Unknown
        }
    }

    /// The unit's name, plural, as a legend says it ("metres", "US survey feet").
    pub fn name(&self) -> String {
        match self {
            LinearUnit::Metre => "metres".into(),
            LinearUnit::Foot => "feet".into(),
            LinearUnit::UsSurveyFoot => "US survey feet".into(),
            LinearUnit::Other(n, _) => n.clone(),
            LinearUnit::Unknown => "coordinate units".into(),
        }
    }

    /// The short symbol after a number ("m", "ft"), empty when unknown.
    pub fn symbol(&self) -> &str {
        match self {
            LinearUnit::Metre => "m",
            LinearUnit::Foot | LinearUnit::UsSurveyFoot => "ft",
            LinearUnit::Other(n, _) => n,
            LinearUnit::Unknown => "",
        }
    }

    /// A length as a scale bar labels it: metres as km, m, cm or mm; feet as ft (or
    /// inches below a foot); other units by name; no trailing zeros.
    pub fn length_label(&self, len: f64) -> String {
        let (v, unit) = match self {
            LinearUnit::Metre if len >= 1000.0 => (len / 1000.0, "km".to_string()),
            LinearUnit::Metre if len >= 1.0 => (len, "m".into()),
            LinearUnit::Metre if len >= 0.01 => (len * 100.0, "cm".into()),
            LinearUnit::Metre => (len * 1000.0, "mm".into()),
            LinearUnit::Foot | LinearUnit::UsSurveyFoot if len < 1.0 => (len * 12.0, "in".into()),
            LinearUnit::Foot | LinearUnit::UsSurveyFoot => (len, "ft".into()),
            LinearUnit::Other(n, _) => (len, n.clone()),
            LinearUnit::Unknown => (len, "coordinate units".into()),
        };
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        format!("{s} {unit}")
    }

    /// The name written in the JSON report (`None` when unknown).
    pub fn report_name(&self) -> Option<String> {
        (*self != LinearUnit::Unknown).then(|| match self {
            LinearUnit::Metre => "metre".into(),
            LinearUnit::Foot => "foot".into(),
            LinearUnit::UsSurveyFoot => "US survey foot".into(),
            other => other.name(),
        })
    }
}

/// In the JSON report: [`LinearUnit::report_name`] (null when unknown).
impl serde::Serialize for LinearUnit {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.report_name().serialize(s)
    }
}

/// The unit of a length in metres, named `name` where it is none of the known ones.
fn from_metres(name: &str, m: f64) -> LinearUnit {
    if (m - 1.0).abs() < 1e-6 {
        LinearUnit::Metre
    } else if (m - 0.3048).abs() < 1e-9 {
        LinearUnit::Foot
    } else if (m - 1200.0 / 3937.0).abs() < 1e-9 {
        LinearUnit::UsSurveyFoot
    } else {
        LinearUnit::Other(name.to_string(), m)
    }
}

/// The first linear unit of a WKT (1 or 2) CRS: `UNIT` or `LENGTHUNIT` elements whose
/// name is no angle or scale unit, in order; the horizontal CRS comes first in a
/// compound one, and a geographic CRS's angular unit is skipped.
pub fn from_wkt(wkt: &str) -> LinearUnit {
    let mut rest = wkt;
    while let Some(i) = rest.find("UNIT[") {
        let keyword_start = rest[..i]
            .rfind(|c: char| !c.is_ascii_alphabetic())
            .map_or(0, |j| j + 1);
        let keyword = &rest[keyword_start..i];
        rest = &rest[i + 5..];
        if matches!(keyword, "ANGLE" | "SCALE" | "TIME" | "PARAMETRIC") {
            continue;
        }
        let mut parts = rest.splitn(3, ['"', ',']);
        let (_, name) = (parts.next(), parts.next().unwrap_or(""));
        let after = rest.split('"').nth(2).unwrap_or("");
        let factor: Option<f64> = after
            .trim_start_matches(',')
            .split([',', ']'])
            .next()
            .and_then(|f| f.trim().parse().ok());
        let lower = name.to_ascii_lowercase();
        if ["degree", "radian", "grad", "arc", "unity", "ppm", "second"]
            .iter()
            .any(|a| lower.contains(a))
        {
            continue;
        }
        return match factor {
            Some(m) if m > 0.0 => from_metres(name, m),
            _ if lower.contains("metre") || lower.contains("meter") => LinearUnit::Metre,
            _ if lower.contains("survey") => LinearUnit::UsSurveyFoot,
            _ if lower.contains("foot") || lower.contains("feet") => LinearUnit::Foot,
            _ => LinearUnit::Unknown,
        };
    }
    LinearUnit::Unknown
}

/// ProjLinearUnitsGeoKey (3076) of a GeoKeyDirectoryTag: EPSG 9001 metre, 9002 foot,
/// 9003 US survey foot; absent (a projected CRS's unit is implied by its EPSG code, which
/// needs a CRS database): unknown.
pub fn from_geokeys(p: &[u8]) -> LinearUnit {
    let u16_at = |o: usize| p.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let n = u16_at(6).unwrap_or(0) as usize;
    for k in 0..n {
        let o = 8 + 8 * k;
        let (Some(id), Some(loc), Some(val)) = (u16_at(o), u16_at(o + 2), u16_at(o + 6)) else {
            break;
        };
        if id == 3076 && loc == 0 {
            return match val {
                9001 => LinearUnit::Metre,
                9002 => LinearUnit::Foot,
                9003 => LinearUnit::UsSurveyFoot,
                _ => LinearUnit::Unknown,
            };
        }
    }
    LinearUnit::Unknown
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wkt1_projected_in_us_feet() {
        let w = r#"PROJCS["NAD_1983_HARN_Lambert_Conformal_Conic",GEOGCS["GCS_North_American_1983_HARN",DATUM["NAD83_High_Accuracy_Regional_Network",SPHEROID["GRS_1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["Degree",0.017453292519943295]],PROJECTION["Lambert_Conformal_Conic_2SP"],UNIT["foot_survey_us",0.3048006096012192]]"#;
        assert_eq!(from_wkt(w), LinearUnit::UsSurveyFoot);
    }

    #[test]
    fn wkt2_and_compound_in_metres() {
        let w = r#"COMPOUNDCRS["x",PROJCRS["ETRS89 / UTM 32N",BASEGEOGCRS["ETRS89",ANGLEUNIT["degree",0.0174532925199433]],CONVERSION["UTM zone 32N"],CS[Cartesian,2],AXIS["easting",east,LENGTHUNIT["metre",1]]],VERTCRS["h",CS[vertical,1],AXIS["up",up,LENGTHUNIT["foot",0.3048]]]]"#;
        assert_eq!(from_wkt(w), LinearUnit::Metre);
        assert_eq!(from_wkt("LOCAL_CS[\"x\"]"), LinearUnit::Unknown);
    }

    #[test]
    fn geokeys_linear_unit() {
        // Header (1, 1, 0, 2 keys), then 3072 = 32610 and 3076 = 9002.
        let mut p = Vec::new();
        for v in [1u16, 1, 0, 2, 3072, 0, 1, 32610, 3076, 0, 1, 9002] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(from_geokeys(&p), LinearUnit::Foot);
        assert_eq!(from_geokeys(&p[..16]), LinearUnit::Unknown);
    }

    #[test]
    fn labels_say_the_unit() {
        assert_eq!(LinearUnit::Metre.length_label(0.73591), "73.591 cm");
        assert_eq!(LinearUnit::UsSurveyFoot.length_label(200.0), "200 ft");
        assert_eq!(LinearUnit::Foot.length_label(0.5), "6 in");
        assert_eq!(
            LinearUnit::Unknown.length_label(20.0),
            "20 coordinate units"
        );
    }
}
