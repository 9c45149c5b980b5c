//! The removal map (`--map FILE.png|FILE.svg`): a plan view and a side view of the
//! cloud, kept points as a grey density raster (log scale), removed points in colour
//! by pass, with a legend, a scale bar and a title.
//!
//! Memory is O(pixels), not O(points): the views are rasters of fixed size (the plan
//! fits 1600 × 1000 pixels, aspect kept), filled in one streaming pass over the store
//! with the final state by id. Each pixel holds saturating kept and removed counts
//! (`u16`) and the lowest pass that removed a point there (`u8`): 5 bytes a pixel, and
//! 3 more for the RGB canvas while drawing. The arrays come from the run's [`Scratch`],
//! so they are charged to the memory budget.
//!
//! Text needs glyphs, and no system font can be assumed: a 5 × 7 bitmap font of
//! printable ASCII is embedded. The SVG holds the same raster as one base64 PNG
//! `<image>` plus vector text, legend swatches and scale bar, so its size is bounded by
//! the pixels whatever the cloud's size.

use crate::report::{PassReport, RunReport};
use pointsieve_core::ids::{Fate, PointState};
use pointsieve_core::run::Cancel;
use pointsieve_core::{Error, Result};
use pointsieve_engine::Store;
use pointsieve_engine::beam::Mixed;
use pointsieve_engine::scratch::{Scratch, ScratchVec};
use std::path::Path;

/// Largest plan view, in pixels (width, height); the cloud's aspect is kept inside it.
pub const PLAN_MAX: [usize; 2] = [1600, 1000];
/// Height bounds of the side view: a flatter or taller cloud is exaggerated or
/// compressed vertically (the label says by how much).
pub const SIDE_HEIGHT: [usize; 2] = [80, 360];
/// Passes with their own colour; later passes share the last one.
pub const PASS_COLOURS: usize = 9;

/// The map's file format, from its extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A PNG image.
    Png,
    /// An SVG document (the raster embedded as PNG, the text as vectors).
    Svg,
}

impl Format {
    /// The format of `path` (`.png` or `.svg`, any case), if known.
    pub fn of(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "png" => Some(Format::Png),
            "svg" => Some(Format::Svg),
            _ => None,
        }
    }
}

/// How points land on the two views. Coordinates are about the minimum corner of the
/// participating points (the store's frame), so they lie in `[0, extent]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Extent of the participating points (x, y, z).
    pub extent: [f64; 3],
    /// Metres (coordinate units) per pixel of the plan view, and of the side view's
    /// horizontal axis.
    pub mpp: f64,
    /// Plan view size in pixels (width: x, height: y).
    pub plan: [usize; 2],
    /// The horizontal axis of the side view: the longer of x (0) and y (1).
    pub side_axis: usize,
    /// Side view size in pixels (width: `side_axis`, height: z).
    pub side: [usize; 2],
    /// Coordinate units per pixel of the side view's z axis.
    pub z_mpp: f64,
}

impl Frame {
    /// The frame for a cloud of this extent.
    pub fn new(extent: [f64; 3]) -> Frame {
        let e = extent.map(|v| if v.is_finite() { v.max(0.0) } else { 0.0 });
        let mut mpp = (e[0] / PLAN_MAX[0] as f64).max(e[1] / PLAN_MAX[1] as f64);
        if mpp <= 0.0 {
            mpp = 1.0;
        }
        let px = |len: f64, max: usize| ((len / mpp).ceil() as usize).clamp(1, max);
        let plan = [px(e[0], PLAN_MAX[0]), px(e[1], PLAN_MAX[1])];
        let side_axis = if e[0] >= e[1] { 0 } else { 1 };
        let natural = (e[2] / mpp).ceil() as usize;
        let side_h = natural.clamp(SIDE_HEIGHT[0], SIDE_HEIGHT[1]);
        // A flat cloud, or one whose height fits, keeps the plan's scale.
        let z_mpp = if e[2] <= 0.0 || natural == side_h {
            mpp
        } else {
            e[2] / side_h as f64
        };
        Frame {
            extent: e,
            mpp,
            plan,
            side_axis,
            side: [plan[side_axis], side_h],
            z_mpp,
        }
    }

    /// Column and row of a point (about the minimum corner) in the plan view: x to the
    /// right, y up.
    pub fn plan_pixel(&self, p: [f64; 3]) -> (usize, usize) {
        let c = cell(p[0], self.mpp, self.plan[0]);
        let r = cell(p[1], self.mpp, self.plan[1]);
        (c, self.plan[1] - 1 - r)
    }

    /// Column and row of a point in the side view: the longer horizontal axis to the
    /// right, z up (a cloud with no height sits in the middle row).
    pub fn side_pixel(&self, p: [f64; 3]) -> (usize, usize) {
        let c = cell(p[self.side_axis], self.mpp, self.side[0]);
        let r = if self.extent[2] <= 0.0 {
            self.side[1] / 2
        } else {
            cell(p[2], self.z_mpp, self.side[1])
        };
        (c, self.side[1] - 1 - r)
    }

    /// Vertical exaggeration of the side view (1 when its aspect is kept).
    pub fn exaggeration(&self) -> f64 {
        self.mpp / self.z_mpp
    }
}

/// The pixel index of coordinate `v` at `mpp` units a pixel, clamped into `0..n` (the
/// maximum lands on the last pixel).
fn cell(v: f64, mpp: f64, n: usize) -> usize {
    let i = v / mpp;
    // Truncation is the floor for i >= 0 (and cheaper: no libm call); NaN lands on 0.
    if i >= 0.0 { (i as usize).min(n - 1) } else { 0 }
}

/// One view's counts: kept and removed points per pixel (saturating) and the lowest
/// pass that removed a point there (0: none).
struct View {
    w: usize,
    h: usize,
    kept: ScratchVec<u16>,
    removed: ScratchVec<u16>,
    pass: ScratchVec<u8>,
}

impl View {
    fn new(w: usize, h: usize, scratch: &Scratch, name: &str) -> Result<View> {
        Ok(View {
            w,
            h,
            kept: scratch.alloc::<u16>(w * h, &format!("map-{name}-kept.bin"))?,
            removed: scratch.alloc::<u16>(w * h, &format!("map-{name}-removed.bin"))?,
            pass: scratch.alloc::<u8>(w * h, &format!("map-{name}-pass.bin"))?,
        })
    }

    #[inline]
    fn add(&mut self, c: usize, r: usize, removed: Option<u8>) {
        let i = r * self.w + c;
        match removed {
            None => {
                let k = &mut self.kept.as_mut_slice()[i];
                *k = k.saturating_add(1);
            }
            Some(p) => {
                let n = &mut self.removed.as_mut_slice()[i];
                *n = n.saturating_add(1);
                let q = &mut self.pass.as_mut_slice()[i];
                if *q == 0 || p < *q {
                    *q = p;
                }
            }
        }
    }

    /// True if removed pixels cover at most [`SPARSE`] of the view.
    fn sparse(&self) -> bool {
        let n = self.pass.as_slice().iter().filter(|&&p| p != 0).count();
        n as f64 <= SPARSE * self.pass.len() as f64
    }

    fn bytes(&self) -> usize {
        self.kept.len() * 2 + self.removed.len() * 2 + self.pass.len()
    }
}

/// The accumulated map: both views' counts. Its size depends only on the frame.
pub struct Raster {
    /// Where points land.
    pub frame: Frame,
    plan: View,
    side: View,
    points: u64,
    ignored: u64,
}

impl Raster {
    /// Empty views for `frame`, their arrays taken from `scratch`.
    pub fn new(frame: Frame, scratch: &Scratch) -> Result<Raster> {
        Ok(Raster {
            frame,
            plan: View::new(frame.plan[0], frame.plan[1], scratch, "plan")?,
            side: View::new(frame.side[0], frame.side[1], scratch, "side")?,
            points: 0,
            ignored: 0,
        })
    }

    /// Adds one point (about the minimum corner) with its final state. Ignored points
    /// are counted but not drawn (they have no place in the store).
    #[inline]
    pub fn add(&mut self, p: [f64; 3], state: PointState) {
        let removed = match state.fate() {
            Fate::Alive => None,
            Fate::Removed(pass) => Some(pass),
            Fate::Ignored => {
                self.ignored += 1;
                return;
            }
        };
        self.points += 1;
        match removed {
            Some(pass) => self.add_removed(p, pass),
            None => {
                let (c, r) = self.frame.plan_pixel(p);
                self.plan.add(c, r, None);
                let (c, r) = self.frame.side_pixel(p);
                self.side.add(c, r, None);
            }
        }
    }

    /// Adds every point of the store (one pass in slot order), with its state by id;
    /// the points of `mixed` (the scanner's mixed pixels, removed before the passes)
    /// drawn in their own colour.
    pub fn add_store(
        &mut self,
        store: &Store,
        state: &[PointState],
        mixed: Option<&Mixed>,
        cancel: &Cancel,
    ) -> Result<()> {
        let [x, y, z] = store.axes();
        for (s, id) in store.ids().iter().enumerate() {
            if s % (1 << 20) == 0 {
                cancel.check()?;
            }
            let g = id.0 as usize;
            let p = [x[s], y[s], z[s]];
            let st = state[g];
            if !st.is_alive() && mixed.is_some_and(|m| m.contains(g)) {
                self.points += 1;
                self.add_removed(p, MIXED_PASS);
            } else {
                self.add(p, st);
            }
        }
        Ok(())
    }

    fn add_removed(&mut self, p: [f64; 3], pass: u8) {
        let (c, r) = self.frame.plan_pixel(p);
        self.plan.add(c, r, Some(pass));
        let (c, r) = self.frame.side_pixel(p);
        self.side.add(c, r, Some(pass));
    }

    /// Records points that take no part (they are not in the store): the legend says
    /// how many were not drawn.
    pub fn add_ignored(&mut self, n: u64) {
        self.ignored += n;
    }

    /// Bytes of the count arrays (heap or mapped): fixed by the frame, whatever the
    /// number of points.
    pub fn bytes(&self) -> usize {
        self.plan.bytes() + self.side.bytes()
    }

    /// Points drawn so far.
    pub fn points(&self) -> u64 {
        self.points
    }

    /// Kept count, removed count and lowest removing pass at a plan pixel.
    pub fn plan_at(&self, c: usize, r: usize) -> (u16, u16, u8) {
        let i = r * self.plan.w + c;
        (
            self.plan.kept.as_slice()[i],
            self.plan.removed.as_slice()[i],
            self.plan.pass.as_slice()[i],
        )
    }
}

/// The largest "nice" length (1, 2 or 5 × 10^k) not above `max` (`max` > 0).
pub fn nice_length(max: f64) -> f64 {
    if !(max > 0.0 && max.is_finite()) {
        return 1.0;
    }
    let k = max.log10().floor();
    let base = 10f64.powf(k);
    // log10 rounding can put `max` just below the decade it names.
    let (base, f) = if max / base < 1.0 {
        (base / 10.0, max / base * 10.0)
    } else {
        (base, max / base)
    };
    let m = if f >= 5.0 {
        5.0
    } else if f >= 2.0 {
        2.0
    } else {
        1.0
    };
    m * base
}

/// 1234567 as "1,234,567".
fn grouped(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::with_capacity(s.len() + s.len() / 3);
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

// Palette indices of the drawing.
const WHITE: u8 = 0;
const BLACK: u8 = 1;
const FRAME: u8 = 2;
const DIM: u8 = 3;
/// First pass colour; PASS_COLOURS entries follow.
const PASS0: u8 = 4;
/// The mixed pixels' colour (after the pass colours, before the ramp).
const MIXED_COLOUR: u8 = PASS0 + PASS_COLOURS as u8;
/// First (lightest) grey of the density ramp; the ramp runs to index 255.
const GREY0: u8 = 16;
/// The pass value a view records for a mixed pixel: above every pass's (passes end at
/// 254), so where a pass removed points beside it the pass's colour wins.
const MIXED_PASS: u8 = 255;
/// The mixed pixels' colour: black, apart from the pass colours and the grey ramp
/// (whose darkest is a dark grey).
const MIXED_RGB: [u8; 3] = [0, 0, 0];

/// Pass colours (colour-blind-aware, distinct from grey): red, blue, orange, green,
/// purple, magenta, cyan, brown, olive.
const PASS_RGB: [[u8; 3]; PASS_COLOURS] = [
    [0xe0, 0x1b, 0x24],
    [0x1c, 0x71, 0xd8],
    [0xff, 0x8c, 0x00],
    [0x2e, 0xa0, 0x2e],
    [0x91, 0x41, 0xac],
    [0xe3, 0x3e, 0xb0],
    [0x00, 0xb5, 0xc8],
    [0x8c, 0x56, 0x4b],
    [0xa8, 0xa8, 0x10],
];

/// The palette: white, black, frame grey, dim text, the pass colours, the grey ramp.
fn palette() -> Vec<[u8; 3]> {
    let mut p = vec![[0u8; 3]; 256];
    p[WHITE as usize] = [255, 255, 255];
    p[BLACK as usize] = [0, 0, 0];
    p[FRAME as usize] = [0x80, 0x80, 0x80];
    p[DIM as usize] = [0x50, 0x50, 0x50];
    for (i, c) in PASS_RGB.iter().enumerate() {
        p[PASS0 as usize + i] = *c;
    }
    p[MIXED_COLOUR as usize] = MIXED_RGB;
    let n = 256 - GREY0 as usize;
    for i in 0..n {
        // From a light grey (sparse) to near black (densest).
        let g = (230.0 - 180.0 * i as f64 / (n - 1) as f64).round() as u8;
        p[GREY0 as usize + i] = [g, g, g];
    }
    p
}

/// Palette index by pass number: the passes that removed points get the colours in
/// order (a pass that removed nothing takes none); from the ninth on they share the last.
/// Lower passes get lower indices, so "lowest pass wins" compares indices.
fn pass_colours(passes: &[PassReport]) -> [u8; 256] {
    let mut c = [PASS0 + PASS_COLOURS as u8 - 1; 256];
    let removing = passes.iter().filter(|p| p.removed > 0 && p.pass < 256);
    for (rank, p) in removing.enumerate() {
        c[p.pass] = PASS0 + rank.min(PASS_COLOURS - 1) as u8;
    }
    c[MIXED_PASS as usize] = MIXED_COLOUR;
    c
}

/// The stage's name without its parenthesised detail ("shift (tail ...)": "shift").
fn short_stage(stage: &str) -> &str {
    stage.split(" (").next().unwrap_or(stage)
}

/// A removed pixel with at most this many removed neighbours (of 8) is drawn 3 × 3.
const GROW_MAX_NEIGHBOURS: usize = 2;

/// Where removed pixels cover at most this share of a view, each is drawn in full
/// colour and small groups are grown; above it the colour's strength follows the
/// pixel's share of removed points and their density, so a view full of scattered
/// noise does not turn into one solid colour.
const SPARSE: f64 = 0.02;

/// Colour strength of removed pixels in a dense view: at least this much.
const DENSE_ALPHA: f64 = 0.35;

/// An RGB drawing, three bytes a pixel (from the run's scratch: charged to the budget
/// like the counts).
struct Canvas {
    w: usize,
    h: usize,
    px: ScratchVec<u8>,
    palette: Vec<[u8; 3]>,
}

impl Canvas {
    /// A white canvas.
    fn new(w: usize, h: usize, scratch: &Scratch) -> Result<Canvas> {
        let mut px = scratch.alloc::<u8>(3 * w * h, "map-canvas.bin")?;
        px.as_mut_slice().fill(255);
        Ok(Canvas {
            w,
            h,
            px,
            palette: palette(),
        })
    }

    fn put(&mut self, i: usize, rgb: [u8; 3]) {
        self.px.as_mut_slice()[3 * i..3 * i + 3].copy_from_slice(&rgb);
    }

    fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, c: u8) {
        let rgb = self.palette[c as usize];
        for r in y.min(self.h)..(y + h).min(self.h) {
            for col in x.min(self.w)..(x + w).min(self.w) {
                self.put(r * self.w + col, rgb);
            }
        }
    }

    /// A one-pixel frame just outside the box.
    fn frame(&mut self, x: usize, y: usize, w: usize, h: usize, c: u8) {
        self.rect(x - 1, y - 1, w + 2, 1, c);
        self.rect(x - 1, y + h, w + 2, 1, c);
        self.rect(x - 1, y - 1, 1, h + 2, c);
        self.rect(x + w, y - 1, 1, h + 2, c);
    }

    fn text(&mut self, x: usize, y: usize, s: &str, c: u8) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let x0 = x + i * ADVANCE;
            for (col, bits) in g.iter().enumerate() {
                for row in 0..8 {
                    if bits >> row & 1 == 1 {
                        self.rect(x0 + col * SCALE, y + row * SCALE, SCALE, SCALE, c);
                    }
                }
            }
        }
    }

    /// Draws a view's counts at (x, y): kept points grey by log density, removed
    /// pixels in the colour of their lowest pass over it. In a sparse view (removed
    /// pixels at most [`SPARSE`] of it) the colour is solid and removed pixels with at
    /// most [`GROW_MAX_NEIGHBOURS`] removed neighbours are grown to 3 × 3, so lone
    /// noise points show; in a dense view its strength is the pixel's removed share
    /// times its removed density (log, relative to the 99th percentile), at least
    /// [`DENSE_ALPHA`].
    fn view(&mut self, x: usize, y: usize, v: &View, colours: &[u8; 256]) {
        let kept = v.kept.as_slice();
        let removed = v.removed.as_slice();
        let pass = v.pass.as_slice();
        let max = kept.iter().copied().max().unwrap_or(0);
        let ln_max = (1.0 + max as f64).ln();
        let ramp = (255 - GREY0) as f64;
        let sparse = v.sparse();
        let ln_p99 = (1.0 + percentile_99(removed) as f64).ln();
        for r in 0..v.h {
            for c in 0..v.w {
                let i = r * v.w + c;
                let k = kept[i];
                let grey = if k > 0 {
                    let t = (1.0 + k as f64).ln() / ln_max;
                    self.palette[(GREY0 + (t * ramp).round() as u8) as usize]
                } else {
                    [255; 3]
                };
                let rgb = if pass[i] == 0 {
                    if k == 0 {
                        continue;
                    }
                    grey
                } else {
                    let colour = self.palette[colours[pass[i] as usize] as usize];
                    let a = if sparse {
                        1.0
                    } else {
                        let n = removed[i] as f64;
                        let share = n / (n + k as f64);
                        let density = ((1.0 + n).ln() / ln_p99).min(1.0);
                        DENSE_ALPHA + (1.0 - DENSE_ALPHA) * share * density
                    };
                    blend(grey, colour, a)
                };
                self.put((y + r) * self.w + x + c, rgb);
            }
        }
        if !sparse {
            return;
        }
        let is_removed = |c: isize, r: isize| -> bool {
            c >= 0 && r >= 0 && (c as usize) < v.w && (r as usize) < v.h && {
                pass[r as usize * v.w + c as usize] != 0
            }
        };
        // Highest colour first, so where grown pixels meet the lowest pass wins (as
        // within a pixel).
        for colour in (PASS0..=MIXED_COLOUR).rev() {
            let rgb = self.palette[colour as usize];
            for r in 0..v.h as isize {
                for c in 0..v.w as isize {
                    let p = pass[r as usize * v.w + c as usize];
                    if p == 0 || colours[p as usize] != colour {
                        continue;
                    }
                    let neighbours = (-1..=1)
                        .flat_map(|dr| (-1..=1).map(move |dc| (dc, dr)))
                        .filter(|&(dc, dr)| (dc, dr) != (0, 0) && is_removed(c + dc, r + dr))
                        .count();
                    if neighbours > GROW_MAX_NEIGHBOURS {
                        continue;
                    }
                    for dr in -1..=1 {
                        for dc in -1..=1 {
                            let (cc, rr) = (c + dc, r + dr);
                            // A pixel with removed points of its own keeps its colour.
                            if cc < 0
                                || rr < 0
                                || cc as usize >= v.w
                                || rr as usize >= v.h
                                || is_removed(cc, rr)
                            {
                                continue;
                            }
                            self.put((y + rr as usize) * self.w + x + cc as usize, rgb);
                        }
                    }
                }
            }
        }
    }
}

/// `a` of the way from `base` to `top`.
fn blend(base: [u8; 3], top: [u8; 3], a: f64) -> [u8; 3] {
    [0, 1, 2].map(|i| (base[i] as f64 * (1.0 - a) + top[i] as f64 * a).round() as u8)
}

/// The 99th percentile of the non-zero counts (1 if there are none), from a histogram
/// of bounded size.
fn percentile_99(counts: &[u16]) -> u16 {
    const BINS: usize = 1024;
    let mut hist = [0u64; BINS];
    let mut n = 0u64;
    for &c in counts.iter().filter(|&&c| c > 0) {
        hist[(c as usize).min(BINS - 1)] += 1;
        n += 1;
    }
    let want = n - n / 100;
    let mut seen = 0;
    for (v, &h) in hist.iter().enumerate() {
        seen += h;
        if seen >= want && h > 0 {
            return v.max(1) as u16;
        }
    }
    1
}

/// Text drawn beside the raster: bitmap glyphs in the PNG, `<text>` in the SVG.
struct Label {
    x: usize,
    y: usize,
    text: String,
    colour: u8,
}

/// A filled box beside the raster (swatches, the scale bar); `ramp` fills it with the
/// grey density ramp, left (sparse) to right (dense).
struct Swatch {
    x: usize,
    y: usize,
    w: usize,
    h: usize,
    colour: u8,
    ramp: bool,
}

/// Everything drawn besides the two views, and where the views go.
struct Layout {
    w: usize,
    h: usize,
    plan_at: (usize, usize),
    side_at: (usize, usize),
    labels: Vec<Label>,
    swatches: Vec<Swatch>,
}

const SCALE: usize = 2;
const ADVANCE: usize = 6 * SCALE;
const LINE: usize = 10 * SCALE;
const MARGIN: usize = 16;
const LEGEND_W: usize = 420;

/// What the title and legend say about the run.
pub struct Summary {
    /// The input as titled ("a.las", "a.las + 3 more").
    pub input: String,
    /// Records in all inputs.
    pub points: u64,
    /// Detector name.
    pub method: String,
    /// Per-pass statistics (stage names and removed counts).
    pub passes: Vec<PassReport>,
    /// Mixed pixels the scanner's view removed before the passes.
    pub mixed: u64,
    /// The minimum corner the views are drawn about.
    pub origin: [f64; 3],
    /// The coordinates' unit (from the inputs' CRS) the scale bar is labelled in.
    pub unit: crate::units::LinearUnit,
}

impl Summary {
    /// The summary of a run's report; `inputs` are the plan's (standard input is
    /// titled `<stdin>`, not by its spool file).
    pub fn of(report: &RunReport, inputs: &[crate::plan::Input], method: &str) -> Summary {
        let name = |i: &crate::plan::Input| {
            if i.is_stdin() {
                crate::stdin::NAME.to_string()
            } else {
                file_name(&i.path)
            }
        };
        let input = match inputs {
            [] => String::new(),
            [one] => name(one),
            [first, rest @ ..] => format!("{} + {} more", name(first), rest.len()),
        };
        Summary {
            input,
            points: report.points,
            method: method.to_string(),
            passes: report.passes.clone(),
            mixed: report.mixed_pixels.as_ref().map_or(0, |m| m.removed),
            origin: report.origin,
            unit: report.unit.clone(),
        }
    }
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Cuts `s` to `n` characters (ASCII only: the font has no other glyphs).
fn fit(s: &str, n: usize) -> String {
    let s: String = s
        .chars()
        .map(|c| if (' '..='~').contains(&c) { c } else { '?' })
        .collect();
    if s.len() <= n {
        s
    } else {
        format!("{}...", &s[..n.saturating_sub(3)])
    }
}

/// Labels and swatches as a layout collects them.
#[derive(Default)]
struct Ink {
    labels: Vec<Label>,
    swatches: Vec<Swatch>,
}

impl Ink {
    fn label(&mut self, x: usize, y: usize, text: String, colour: u8) {
        self.labels.push(Label { x, y, text, colour });
    }
    /// A filled box (`ramp`: the density ramp instead of one colour).
    fn swatch(&mut self, x: usize, y: usize, w: usize, h: usize, colour: u8, ramp: bool) {
        self.swatches.push(Swatch {
            x,
            y,
            w,
            h,
            colour,
            ramp,
        });
    }
}

fn layout(raster: &Raster, s: &Summary) -> Layout {
    let f = &raster.frame;
    let mut ink = Ink::default();
    let views_w = f.plan[0].max(f.side[0]);
    let w = MARGIN + views_w.max(600) + 24 + LEGEND_W + MARGIN;
    title(&mut ink, s, (w - 2 * MARGIN) / ADVANCE);
    let y = MARGIN + 3 * LINE;
    ink.label(MARGIN, y, "plan view (x right, y up)".into(), BLACK);
    let plan_at = (MARGIN + 1, y + LINE);
    let side_y = plan_at.1 + f.plan[1] + 1 + LINE;
    let axis = ["x", "y"][f.side_axis];
    let e = f.exaggeration();
    let vert = if (e - 1.0).abs() < 1e-9 {
        String::new()
    } else if e > 1.0 {
        format!(", height x{e:.1}")
    } else {
        format!(", height x{e:.2}")
    };
    ink.label(
        MARGIN,
        side_y,
        format!("side view ({axis} right, z up{vert})"),
        BLACK,
    );
    let side_at = (MARGIN + 1, side_y + LINE);

    // The legend column, right of the views.
    let lx = MARGIN + views_w.max(600) + 24;
    let mut ly = legend(&mut ink, raster, s, lx, y);
    ly = scale_bar(&mut ink, f, s, lx, ly + LINE);
    ly = corner(&mut ink, f, s, lx, ly + 2 * LINE);
    let h = (side_at.1 + f.side[1] + 1 + MARGIN).max(ly + MARGIN);
    Layout {
        w,
        h,
        plan_at,
        side_at,
        labels: ink.labels,
        swatches: ink.swatches,
    }
}

/// The two title lines: the input, then what was removed by what.
fn title(ink: &mut Ink, s: &Summary, chars: usize) {
    let removed: u64 = s.mixed + s.passes.iter().map(|p| p.removed).sum::<u64>();
    let pct = if s.points == 0 {
        0.0
    } else {
        100.0 * removed as f64 / s.points as f64
    };
    let head = format!("pointsieve removal map: {}", s.input);
    ink.label(MARGIN, MARGIN, fit(&head, chars), BLACK);
    let stages = s.passes.len();
    let line = format!(
        "{} points, {} removed ({pct:.2}%) by {} in {stages} stage{}",
        grouped(s.points),
        grouped(removed),
        s.method,
        if stages == 1 { "" } else { "s" }
    );
    ink.label(MARGIN, MARGIN + LINE, fit(&line, chars), DIM);
}

/// The legend from `(lx, ly)`: the kept points' ramp, one swatch a removing pass (the
/// last colour shared by the passes beyond the palette), the ignored count, how each
/// view is shaded. Returns the next free line.
fn legend(ink: &mut Ink, raster: &Raster, s: &Summary, lx: usize, mut ly: usize) -> usize {
    let tx = lx + 34;
    let lines = (LEGEND_W - 34) / ADVANCE;
    ink.label(lx, ly, "legend".into(), BLACK);
    ly += LINE + 6;
    ink.swatch(lx, ly, 26, 14, GREY0, true);
    ink.label(tx, ly, "kept: density (log)".into(), BLACK);
    ly += LINE + 4;
    ink.label(lx, ly, "removed, by pass:".into(), BLACK);
    ly += LINE + 4;
    let mut entries = pass_entries(&s.passes);
    if s.mixed > 0 {
        let text = format!("mixed pixels (scanner): {}", grouped(s.mixed));
        entries.insert(0, (MIXED_COLOUR, text));
    }
    if entries.is_empty() {
        ink.label(tx, ly, "none".into(), DIM);
        ly += LINE + 4;
    }
    for (colour, text) in entries {
        ink.swatch(lx + 6, ly, 14, 14, colour, false);
        ink.label(tx, ly, fit(&text, lines), BLACK);
        ly += LINE + 4;
    }
    if raster.ignored > 0 {
        let text = format!("{} ignored, not drawn", grouped(raster.ignored));
        ink.label(tx, ly, fit(&text, lines), DIM);
        ly += LINE + 4;
    }
    for (name, v) in [("plan", &raster.plan), ("side", &raster.side)] {
        let how = if v.sparse() {
            "lone ones drawn 3x3"
        } else {
            "shade = share removed"
        };
        ink.label(tx, ly, format!("{name}: {how}"), DIM);
        ly += LINE;
    }
    ly
}

/// (colour, text) of each removing pass; past the palette, the last colour and one
/// line stand for the rest.
fn pass_entries(passes: &[PassReport]) -> Vec<(u8, String)> {
    let removing: Vec<&PassReport> = passes.iter().filter(|p| p.removed > 0).collect();
    let split = removing.len().min(PASS_COLOURS - 1);
    let (own, shared) = if removing.len() > PASS_COLOURS {
        removing.split_at(split)
    } else {
        (&removing[..], &[][..])
    };
    let mut entries: Vec<(u8, String)> = own
        .iter()
        .enumerate()
        .map(|(rank, p)| {
            let text = format!(
                "pass {} {}: {}",
                p.pass,
                short_stage(&p.stage),
                grouped(p.removed)
            );
            (PASS0 + rank as u8, text)
        })
        .collect();
    if let (Some(a), Some(b)) = (shared.first(), shared.last()) {
        let n: u64 = shared.iter().map(|p| p.removed).sum();
        let text = format!("passes {}-{}: {}", a.pass, b.pass, grouped(n));
        entries.push((PASS0 + PASS_COLOURS as u8 - 1, text));
    }
    entries
}

/// The scale bar (a round length between about 120 and 300 pixels, in the CRS's unit)
/// and the pixel size. Returns the next free line.
fn scale_bar(ink: &mut Ink, f: &Frame, s: &Summary, lx: usize, mut ly: usize) -> usize {
    let lines = (LEGEND_W - 34) / ADVANCE;
    let len = nice_length(300.0 * f.mpp);
    let bar = ((len / f.mpp).round() as usize).max(1);
    let head = format!("scale in {}", s.unit.name());
    ink.label(lx, ly, fit(&head, lines + 3), BLACK);
    ly += LINE + 4;
    ink.swatch(lx, ly, bar, 6, BLACK, false);
    for tick in [lx, lx + bar - 1] {
        ink.swatch(tick, ly - 4, 1, 14, BLACK, false);
    }
    ink.label(lx + bar + 10, ly - 4, s.unit.length_label(len), BLACK);
    ly += LINE + 4;
    let pixel = format!("1 pixel = {}", s.unit.length_label(f.mpp));
    ink.label(lx, ly, fit(&pixel, lines + 3), DIM);
    ly
}

/// The minimum corner and the extent. Returns the next free line.
fn corner(ink: &mut Ink, f: &Frame, s: &Summary, lx: usize, mut ly: usize) -> usize {
    let lines = (LEGEND_W - 34) / ADVANCE;
    ink.label(lx, ly, "minimum corner".into(), BLACK);
    ly += LINE + 2;
    for (a, name) in ["x", "y", "z"].iter().enumerate() {
        ink.label(lx, ly, format!("{name} {:.2}", s.origin[a]), DIM);
        ly += LINE;
    }
    ink.label(lx, ly, "extent".into(), BLACK);
    ly += LINE + 2;
    let extent = format!(
        "{:.1} x {:.1} x {:.1}",
        f.extent[0], f.extent[1], f.extent[2]
    );
    ink.label(lx, ly, fit(&extent, lines + 3), DIM);
    ly + LINE
}

/// The frame's numbers, for tools that map points onto the image (stored in a PNG
/// `tEXt` chunk and an SVG `<metadata>` element under the key `pointsieve-map`).
fn geometry(l: &Layout, f: &Frame, origin: [f64; 3]) -> String {
    format!(
        "plan={},{},{},{} side={},{},{},{} mpp={:?} zmpp={:?} axis={} origin={:?},{:?},{:?}",
        l.plan_at.0,
        l.plan_at.1,
        f.plan[0],
        f.plan[1],
        l.side_at.0,
        l.side_at.1,
        f.side[0],
        f.side[1],
        f.mpp,
        f.z_mpp,
        f.side_axis,
        origin[0],
        origin[1],
        origin[2]
    )
}

/// Draws the map and returns the file's bytes; `path` names it in errors.
pub fn render(
    raster: &Raster,
    s: &Summary,
    format: Format,
    path: &Path,
    scratch: &Scratch,
) -> Result<Vec<u8>> {
    let l = layout(raster, s);
    let f = &raster.frame;
    let mut cv = Canvas::new(l.w, l.h, scratch)?;
    let colours = pass_colours(&s.passes);
    for (at, size, v) in [
        (l.plan_at, f.plan, &raster.plan),
        (l.side_at, f.side, &raster.side),
    ] {
        cv.frame(at.0, at.1, size[0], size[1], FRAME);
        cv.view(at.0, at.1, v, &colours);
    }
    let meta = geometry(&l, f, s.origin);
    match format {
        Format::Png => {
            for sw in &l.swatches {
                draw_swatch(&mut cv, sw);
            }
            for t in &l.labels {
                cv.text(t.x, t.y, &t.text, t.colour);
            }
            encode_png(&cv, &meta, path)
        }
        Format::Svg => {
            let png = encode_png(&cv, &meta, path)?;
            Ok(svg(&l, &png, &meta).into_bytes())
        }
    }
}

fn draw_swatch(cv: &mut Canvas, sw: &Swatch) {
    if sw.ramp {
        let n = (255 - GREY0) as usize;
        for i in 0..sw.w {
            let c = GREY0 + (i * n / sw.w.max(2).saturating_sub(1)).min(n) as u8;
            cv.rect(sw.x + i, sw.y, 1, sw.h, c);
        }
    } else {
        cv.rect(sw.x, sw.y, sw.w, sw.h, sw.colour);
    }
}

fn encode_png(cv: &Canvas, meta: &str, path: &Path) -> Result<Vec<u8>> {
    let err = |e: png::EncodingError| Error::io(path, std::io::Error::other(e.to_string()));
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, cv.w as u32, cv.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // zlib level 6: about 1 s for a full-size noisy raster, half the bytes of
        // fdeflate's `Fast`.
        enc.set_compression(png::Compression::Balanced);
        enc.add_text_chunk("pointsieve-map".into(), meta.into())
            .map_err(err)?;
        let mut w = enc.write_header().map_err(err)?;
        w.write_image_data(cv.px.as_slice()).map_err(err)?;
        w.finish().map_err(err)?;
    }
    Ok(out)
}

fn rgb_hex(c: u8) -> String {
    let [r, g, b] = palette()[c as usize];
    format!("#{r:02x}{g:02x}{b:02x}")
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn svg(l: &Layout, png: &[u8], meta: &str) -> String {
    use std::fmt::Write as _;
    let mut s = String::with_capacity(png.len() * 4 / 3 + 8192);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#,
        w = l.w,
        h = l.h
    );
    let _ = writeln!(s, "<metadata id=\"pointsieve-map\">{meta}</metadata>");
    let light = rgb_hex(GREY0);
    let dark = rgb_hex(255);
    let _ = writeln!(
        s,
        r#"<defs><linearGradient id="ramp"><stop offset="0" stop-color="{light}"/><stop offset="1" stop-color="{dark}"/></linearGradient></defs>"#
    );
    let _ = write!(
        s,
        r#"<image x="0" y="0" width="{}" height="{}" style="image-rendering:pixelated" href="data:image/png;base64,"#,
        l.w, l.h
    );
    base64(png, &mut s);
    s.push_str("\"/>\n");
    for sw in &l.swatches {
        let fill = if sw.ramp {
            "url(#ramp)".to_string()
        } else {
            rgb_hex(sw.colour)
        };
        let _ = writeln!(
            s,
            r#"<rect x="{}" y="{}" width="{}" height="{}" fill="{fill}"/>"#,
            sw.x, sw.y, sw.w, sw.h
        );
    }
    for t in &l.labels {
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" font-family="monospace" font-size="16" fill="{}">{}</text>"#,
            t.x,
            t.y + 13,
            rgb_hex(t.colour),
            xml_escape(&t.text)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Standard base64 (RFC 4648, with padding), appended to `out`.
fn base64(bytes: &[u8], out: &mut String) {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    for c in bytes.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for i in 0..4 {
            if i <= c.len() {
                out.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
}

/// The glyph of `c`: five columns, bit 0 the top row, 7 rows and a descender row
/// (printable ASCII; anything else is drawn as `?`).
fn glyph(c: char) -> [u8; 5] {
    let i = c as usize;
    if (32..127).contains(&i) {
        FONT[i - 32]
    } else {
        FONT[b'?' as usize - 32]
    }
}

/// Printable ASCII 0x20..=0x7e in the classic 5 × 7 LCD font, column-major, with
/// descenders (row 8) for g, j, p, q and y.
const FONT: [[u8; 5]; 95] = [
    [0x00, 0x00, 0x00, 0x00, 0x00], // ' '
    [0x00, 0x00, 0x5f, 0x00, 0x00], // !
    [0x00, 0x07, 0x00, 0x07, 0x00], // "
    [0x14, 0x7f, 0x14, 0x7f, 0x14], // #
    [0x24, 0x2a, 0x7f, 0x2a, 0x12], // $
    [0x23, 0x13, 0x08, 0x64, 0x62], // %
    [0x36, 0x49, 0x55, 0x22, 0x50], // &
    [0x00, 0x05, 0x03, 0x00, 0x00], // '
    [0x00, 0x1c, 0x22, 0x41, 0x00], // (
    [0x00, 0x41, 0x22, 0x1c, 0x00], // )
    [0x14, 0x08, 0x3e, 0x08, 0x14], // *
    [0x08, 0x08, 0x3e, 0x08, 0x08], // +
    [0x00, 0x50, 0x30, 0x00, 0x00], // ,
    [0x08, 0x08, 0x08, 0x08, 0x08], // -
    [0x00, 0x60, 0x60, 0x00, 0x00], // .
    [0x20, 0x10, 0x08, 0x04, 0x02], // /
    [0x3e, 0x51, 0x49, 0x45, 0x3e], // 0
    [0x00, 0x42, 0x7f, 0x40, 0x00], // 1
    [0x42, 0x61, 0x51, 0x49, 0x46], // 2
    [0x21, 0x41, 0x45, 0x4b, 0x31], // 3
    [0x18, 0x14, 0x12, 0x7f, 0x10], // 4
    [0x27, 0x45, 0x45, 0x45, 0x39], // 5
    [0x3c, 0x4a, 0x49, 0x49, 0x30], // 6
    [0x01, 0x71, 0x09, 0x05, 0x03], // 7
    [0x36, 0x49, 0x49, 0x49, 0x36], // 8
    [0x06, 0x49, 0x49, 0x29, 0x1e], // 9
    [0x00, 0x36, 0x36, 0x00, 0x00], // :
    [0x00, 0x56, 0x36, 0x00, 0x00], // ;
    [0x08, 0x14, 0x22, 0x41, 0x00], // <
    [0x14, 0x14, 0x14, 0x14, 0x14], // =
    [0x00, 0x41, 0x22, 0x14, 0x08], // >
    [0x02, 0x01, 0x51, 0x09, 0x06], // ?
    [0x32, 0x49, 0x79, 0x41, 0x3e], // @
    [0x7e, 0x11, 0x11, 0x11, 0x7e], // A
    [0x7f, 0x49, 0x49, 0x49, 0x36], // B
    [0x3e, 0x41, 0x41, 0x41, 0x22], // C
    [0x7f, 0x41, 0x41, 0x22, 0x1c], // D
    [0x7f, 0x49, 0x49, 0x49, 0x41], // E
    [0x7f, 0x09, 0x09, 0x09, 0x01], // F
    [0x3e, 0x41, 0x49, 0x49, 0x7a], // G
    [0x7f, 0x08, 0x08, 0x08, 0x7f], // H
    [0x00, 0x41, 0x7f, 0x41, 0x00], // I
    [0x20, 0x40, 0x41, 0x3f, 0x01], // J
    [0x7f, 0x08, 0x14, 0x22, 0x41], // K
    [0x7f, 0x40, 0x40, 0x40, 0x40], // L
    [0x7f, 0x02, 0x0c, 0x02, 0x7f], // M
    [0x7f, 0x04, 0x08, 0x10, 0x7f], // N
    [0x3e, 0x41, 0x41, 0x41, 0x3e], // O
    [0x7f, 0x09, 0x09, 0x09, 0x06], // P
    [0x3e, 0x41, 0x51, 0x21, 0x5e], // Q
    [0x7f, 0x09, 0x19, 0x29, 0x46], // R
    [0x46, 0x49, 0x49, 0x49, 0x31], // S
    [0x01, 0x01, 0x7f, 0x01, 0x01], // T
    [0x3f, 0x40, 0x40, 0x40, 0x3f], // U
    [0x1f, 0x20, 0x40, 0x20, 0x1f], // V
    [0x3f, 0x40, 0x38, 0x40, 0x3f], // W
    [0x63, 0x14, 0x08, 0x14, 0x63], // X
    [0x07, 0x08, 0x70, 0x08, 0x07], // Y
    [0x61, 0x51, 0x49, 0x45, 0x43], // Z
    [0x00, 0x7f, 0x41, 0x41, 0x00], // [
    [0x02, 0x04, 0x08, 0x10, 0x20], // backslash
    [0x00, 0x41, 0x41, 0x7f, 0x00], // ]
    [0x04, 0x02, 0x01, 0x02, 0x04], // ^
    [0x40, 0x40, 0x40, 0x40, 0x40], // _
    [0x00, 0x01, 0x02, 0x04, 0x00], // `
    [0x20, 0x54, 0x54, 0x54, 0x78], // a
    [0x7f, 0x48, 0x44, 0x44, 0x38], // b
    [0x38, 0x44, 0x44, 0x44, 0x20], // c
    [0x38, 0x44, 0x44, 0x48, 0x7f], // d
    [0x38, 0x54, 0x54, 0x54, 0x18], // e
    [0x08, 0x7e, 0x09, 0x01, 0x02], // f
    [0x18, 0xa4, 0xa4, 0xa4, 0x7c], // g
    [0x7f, 0x08, 0x04, 0x04, 0x78], // h
    [0x00, 0x44, 0x7d, 0x40, 0x00], // i
    [0x40, 0x80, 0x84, 0x7d, 0x00], // j
    [0x7f, 0x10, 0x28, 0x44, 0x00], // k
    [0x00, 0x41, 0x7f, 0x40, 0x00], // l
    [0x7c, 0x04, 0x18, 0x04, 0x78], // m
    [0x7c, 0x08, 0x04, 0x04, 0x78], // n
    [0x38, 0x44, 0x44, 0x44, 0x38], // o
    [0xfc, 0x24, 0x24, 0x24, 0x18], // p
    [0x18, 0x24, 0x24, 0x24, 0xfc], // q
    [0x7c, 0x08, 0x04, 0x04, 0x08], // r
    [0x48, 0x54, 0x54, 0x54, 0x20], // s
    [0x04, 0x3f, 0x44, 0x40, 0x20], // t
    [0x3c, 0x40, 0x40, 0x20, 0x7c], // u
    [0x1c, 0x20, 0x40, 0x20, 0x1c], // v
    [0x3c, 0x40, 0x30, 0x40, 0x3c], // w
    [0x44, 0x28, 0x10, 0x28, 0x44], // x
    [0x1c, 0xa0, 0xa0, 0xa0, 0x7c], // y
    [0x44, 0x64, 0x54, 0x4c, 0x44], // z
    [0x00, 0x08, 0x36, 0x41, 0x00], // {
    [0x00, 0x00, 0x7f, 0x00, 0x00], // |
    [0x00, 0x41, 0x36, 0x08, 0x00], // }
    [0x08, 0x04, 0x08, 0x10, 0x08], // ~
];

#[cfg(test)]
mod tests {
    use super::*;

    fn alive() -> PointState {
        PointState::ALIVE
    }

    fn removed(p: u8) -> PointState {
        PointState::removed_in(p)
    }

    #[test]
    fn nice_lengths_round_down_to_1_2_5() {
        for (max, want) in [
            (7.3, 5.0),
            (10.0, 10.0),
            (19.99, 10.0),
            (20.0, 20.0),
            (0.034, 0.02),
            (1999.0, 1000.0),
            (37.5, 20.0),
            (1.0, 1.0),
            (0.001, 0.001),
            (4.999e6, 2e6),
        ] {
            let got = nice_length(max);
            assert!((got - want).abs() <= want * 1e-12, "{max}: {got} != {want}");
            assert!(got <= max * (1.0 + 1e-12));
        }
        assert_eq!(crate::units::LinearUnit::Metre.length_label(50.0), "50 m");
        assert_eq!(crate::units::LinearUnit::Metre.length_label(2000.0), "2 km");
        assert_eq!(crate::units::LinearUnit::Metre.length_label(0.2), "20 cm");
        assert_eq!(
            crate::units::LinearUnit::Metre.length_label(0.125),
            "12.5 cm"
        );
        assert_eq!(crate::units::LinearUnit::Metre.length_label(0.005), "5 mm");
    }

    #[test]
    fn frame_keeps_aspect_and_fits_the_box() {
        let f = Frame::new([200.0, 100.0, 30.0]);
        assert_eq!(f.plan, [1600, 800]);
        assert_eq!(f.mpp, 0.125);
        assert_eq!(f.side_axis, 0);
        assert_eq!(f.side, [1600, 240]);
        assert_eq!(f.exaggeration(), 1.0);
        // Taller than wide: y limits; the side view runs along y.
        let f = Frame::new([10.0, 100.0, 0.5]);
        assert_eq!(f.plan, [100, 1000]);
        assert_eq!(f.side_axis, 1);
        assert_eq!(f.side, [1000, SIDE_HEIGHT[0]]);
        assert!(f.exaggeration() > 1.0);
        // Nothing to span: one pixel, no division by zero.
        let f = Frame::new([0.0, 0.0, 0.0]);
        assert_eq!(f.plan, [1, 1]);
        assert_eq!(f.plan_pixel([0.0; 3]), (0, 0));
        assert_eq!(f.side_pixel([0.0; 3]), (0, SIDE_HEIGHT[0] / 2 - 1));
    }

    #[test]
    fn raster_counts_kept_and_keeps_the_lowest_pass() {
        let f = Frame::new([16.0, 10.0, 1.0]);
        assert_eq!(f.plan, [1600, 1000]);
        let mut r = Raster::new(f, &Scratch::heap()).unwrap();
        // Corners: (0,0) is the bottom-left pixel; the maximum lands on the last one.
        r.add([0.0, 0.0, 0.0], alive());
        r.add([0.001, 0.001, 0.0], alive());
        r.add([16.0, 10.0, 1.0], removed(3));
        r.add([16.0, 10.0, 1.0], removed(2));
        r.add([16.0, 10.0, 1.0], removed(5));
        r.add([5.0, 5.0, 0.5], PointState::IGNORED);
        assert_eq!(r.plan_at(0, 999), (2, 0, 0));
        assert_eq!(r.plan_at(1599, 0), (0, 3, 2));
        assert_eq!(r.plan_at(500, 500), (0, 0, 0));
        assert_eq!(r.points(), 5);
        assert_eq!(r.ignored, 1);
        // A pixel of x in [0.01, 0.02), y in [0.09, 0.1): column 1, row 999 - 9.
        r.add([0.015, 0.095, 0.0], alive());
        assert_eq!(r.plan_at(1, 990), (1, 0, 0));
        // Counts saturate instead of wrapping.
        for _ in 0..70_000 {
            r.add([8.0, 5.0, 0.0], alive());
        }
        assert_eq!(r.plan_at(800, 499).0, u16::MAX);
    }

    /// The map's arrays are fixed by its frame: a million points take the bytes of a
    /// thousand.
    #[test]
    fn raster_size_does_not_grow_with_points() {
        let f = Frame::new([100.0, 80.0, 20.0]);
        let fill = |n: u64| {
            let mut r = Raster::new(f, &Scratch::heap()).unwrap();
            let mut s = 1u64;
            for i in 0..n {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = |k: u32| ((s >> k) & 0xffff) as f64 / 65535.0;
                let st = if i % 50 == 0 { removed(1) } else { alive() };
                r.add([u(0) * 100.0, u(16) * 80.0, u(32) * 20.0], st);
            }
            assert_eq!(r.points(), n);
            r.bytes()
        };
        let small = fill(1_000);
        let big = fill(1_000_000);
        assert_eq!(small, big);
        assert_eq!(small, 5 * (f.plan[0] * f.plan[1] + f.side[0] * f.side[1]));
    }

    #[test]
    fn lone_removed_pixels_grow_and_dense_ones_do_not() {
        let f = Frame::new([100.0, 100.0, 10.0]);
        let mut r = Raster::new(f, &Scratch::heap()).unwrap();
        for i in 0..100 {
            r.add([i as f64, 50.0, 1.0], alive());
        }
        // A lone removed point, a pair side by side (pass 1 and 2), a solid 3 x 3 block.
        let lone = [20.05, 20.05, 5.0];
        r.add(lone, removed(2));
        r.add([60.05, 60.05, 5.0], removed(1));
        r.add([60.15, 60.05, 5.0], removed(2));
        let block = [80.05, 80.05, 5.0];
        for i in 0..3 {
            for j in 0..3 {
                r.add(
                    [80.05 + 0.1 * i as f64, 80.05 + 0.1 * j as f64, 5.0],
                    removed(1),
                );
            }
        }
        let mut cv = Canvas::new(f.plan[0] + 2, f.plan[1] + 2, &Scratch::heap()).unwrap();
        let passes: Vec<PassReport> = (1..=2)
            .map(|pass| PassReport {
                pass,
                removed: 1,
                ..PassReport::default()
            })
            .collect();
        let colours = pass_colours(&passes);
        let pal = palette();
        let pass_index = |p: u8| pal[colours[p as usize] as usize];
        const WHITE: [u8; 3] = [255; 3];
        assert!(r.plan.sparse());
        cv.view(1, 1, &r.plan, &colours);
        let at = |p: [f64; 3], dc: isize, dr: isize| {
            let (c, rr) = f.plan_pixel(p);
            let i = (rr as isize + 1 + dr) as usize * cv.w + (c as isize + 1 + dc) as usize;
            let px = cv.px.as_slice();
            [px[3 * i], px[3 * i + 1], px[3 * i + 2]]
        };
        for dr in -1..=1 {
            for dc in -1..=1 {
                assert_eq!(at(lone, dc, dr), pass_index(2), "{dc},{dr}");
            }
        }
        assert_eq!(at(lone, 2, 0), WHITE);
        let pair = [60.05, 60.05, 5.0];
        assert_eq!(at(pair, 0, 0), pass_index(1));
        assert_eq!(
            at(pair, 1, 0),
            pass_index(2),
            "a removed pixel keeps its own colour"
        );
        assert_eq!(at(pair, 0, -1), pass_index(1), "a pair grows");
        assert_eq!(at(pair, 2, 0), pass_index(2));
        assert_eq!(
            at(pair, 1, 1),
            pass_index(1),
            "the lower pass wins where both grow"
        );
        assert_eq!(at(pair, 3, 0), WHITE);
        for k in 0..3 {
            assert_eq!(at(block, k, 0), pass_index(1));
            assert_eq!(at(block, -1, -k), WHITE, "a dense block is not grown");
            assert_eq!(at(block, k, 1), WHITE, "a dense block is not grown");
        }
        // Kept points are grey.
        let g = at([10.0, 50.0, 1.0], 0, 0);
        assert!(g[0] == g[1] && g[1] == g[2] && g[0] < 255, "{g:?}");
    }

    /// Where removed pixels are many, none is grown, and the colour is strongest where
    /// a pixel's points were all removed.
    #[test]
    fn dense_views_shade_by_removed_share() {
        let f = Frame::new([100.0, 100.0, 10.0]);
        let mut r = Raster::new(f, &Scratch::heap()).unwrap();
        // Every tenth row of pixels has removed points: 8 % of the pixels.
        for i in 0..1000 {
            for j in (0..1000).step_by(10) {
                let p = [i as f64 * 0.1 + 0.05, j as f64 * 0.1 + 0.05, 1.0];
                r.add(p, alive());
                if i % 5 != 4 {
                    r.add(p, removed(1));
                }
            }
        }
        let only = [50.05, 50.55, 1.0];
        r.add(only, removed(1));
        assert!(!r.plan.sparse());
        let passes = [PassReport {
            pass: 1,
            removed: 1,
            ..PassReport::default()
        }];
        let mut cv = Canvas::new(f.plan[0], f.plan[1], &Scratch::heap()).unwrap();
        cv.view(0, 0, &r.plan, &pass_colours(&passes));
        let at = |p: [f64; 3], dc: isize| {
            let (c, rr) = f.plan_pixel(p);
            let i = rr * cv.w + (c as isize + dc) as usize;
            let px = cv.px.as_slice();
            [px[3 * i], px[3 * i + 1], px[3 * i + 2]]
        };
        let red = PASS_RGB[0];
        assert_eq!(at(only, 0), red, "all removed, as dense as the most: solid");
        assert_eq!(at(only, 1), [255; 3], "not grown");
        let half = at([50.05, 50.05, 1.0], 0);
        assert!(
            half != red && half[0] > half[1],
            "half removed: a tint {half:?}"
        );
    }

    #[test]
    fn colours_go_to_the_passes_that_removed_points() {
        let passes: Vec<PassReport> = (1..=12)
            .map(|pass| PassReport {
                pass,
                removed: if pass == 2 { 0 } else { pass as u64 },
                ..PassReport::default()
            })
            .collect();
        let c = pass_colours(&passes);
        assert_eq!(c[1], PASS0);
        assert_eq!(c[3], PASS0 + 1, "pass 2 removed nothing and has no colour");
        assert_eq!(c[9], PASS0 + 7);
        for p in 10..=12 {
            assert_eq!(
                c[p],
                PASS0 + PASS_COLOURS as u8 - 1,
                "the last colour is shared"
            );
        }
        assert_eq!(short_stage("shift (tail within 3x: not cut)"), "shift");
        assert_eq!(short_stage("plane"), "plane");
    }

    #[test]
    fn base64_matches_rfc4648() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foobar", "Zm9vYmFy"),
        ] {
            let mut s = String::new();
            base64(i.as_bytes(), &mut s);
            assert_eq!(s, o);
        }
        assert_eq!(grouped(1234567), "1,234,567");
        assert_eq!(grouped(12), "12");
        assert_eq!(grouped(123456), "123,456");
    }
}
