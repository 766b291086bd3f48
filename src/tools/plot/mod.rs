//! `incline plot`: the panels of the paper's Fig. 3 from an MCAP recording.
//!
//! Place in the data flow: after the run. It reads back what [`crate::recording`]
//! wrote (`/truth/flat`, `/reference`, `/truth`, `/control`, `/tether`, `/timing`,
//! `/phase`) and draws, against time: φ and φ_d, φ̇ and φ̇_d, δ and δ_d, δ̇ and δ̇_d,
//! ϑ_A and ϑ_A,d, ω (body x, y, z), the four commanded rotor forces f_i = k_f w_i²,
//! the tether tension (nominal f_L,n, estimated f̂_L, true), the in-process step
//! wall time and the phase timeline, with touchdown t_L and motor-off t_G marked.
//!
//! Text needs a TrueType font, loaded at run time (no system library is linked):
//! `$INCLINE_FONT`, else DejaVu Sans from the Debian package `fonts-dejavu-core`.

mod read;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Default image size, pixels (width, height).
pub const DEFAULT_SIZE: (u32, u32) = (1600, 2000);

/// Where DejaVu Sans is on Debian/Ubuntu (fonts-dejavu-core) and other layouts.
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
];

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("message on {topic}: {source}")]
    Json {
        topic: String,
        source: serde_json::Error,
    },
    #[error(
        "no TrueType font: set INCLINE_FONT=/path/to/font.ttf or install the Debian \
         package fonts-dejavu-core (looked for {0})"
    )]
    NoFont(String),
    #[error("{0}: not a usable TrueType font")]
    BadFont(String),
    #[error("the recording has no {0} messages (was it written by `incline sim --record`?)")]
    Missing(&'static str),
    #[error("empty time window: {0}")]
    EmptyWindow(String),
    #[error("drawing: {0}")]
    Draw(String),
}

fn draw_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// What to draw.
#[derive(Debug, Clone)]
pub struct PlotOptions {
    /// Window start, s on the recording's clock (sim: the report's time).
    pub from_s: Option<f64>,
    /// Window end, s.
    pub to_s: Option<f64>,
    /// Image size, pixels.
    pub size: (u32, u32),
    /// A TrueType font to use instead of the search ($INCLINE_FONT, DejaVu Sans).
    pub font: Option<PathBuf>,
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            from_s: None,
            to_s: None,
            size: DEFAULT_SIZE,
            font: None,
        }
    }
}

pub use read::{read_recording, Recording};

fn load_font(explicit: Option<&Path>) -> Result<(), PlotError> {
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    let env = std::env::var_os("INCLINE_FONT").map(PathBuf::from);
    let result = LOADED.get_or_init(|| {
        let path = match explicit.map(Path::to_path_buf).or(env) {
            Some(p) => p,
            None => FONT_CANDIDATES
                .iter()
                .map(PathBuf::from)
                .find(|p| p.is_file())
                .ok_or_else(|| format!("nofont:{}", FONT_CANDIDATES.join(", ")))?,
        };
        let bytes = std::fs::read(&path).map_err(|_| format!("nofont:{}", path.display()))?;
        // plotters keeps fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("bad:{}", path.display()))
    });
    match result {
        Ok(()) => Ok(()),
        Err(e) => Err(match e.split_once(':') {
            Some(("bad", p)) => PlotError::BadFont(p.to_string()),
            Some((_, p)) => PlotError::NoFont(p.to_string()),
            None => PlotError::NoFont(e.clone()),
        }),
    }
}

/// Splits a series where consecutive samples are more than `max_gap_s` apart (the
/// reference exists only while armed; a line must not bridge the gap).
fn segments(pts: &[(f64, f64)], max_gap_s: f64) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    for w in pts {
        match out.last_mut() {
            Some(seg) if seg.last().is_some_and(|p| w.0 - p.0 <= max_gap_s) => seg.push(*w),
            _ => out.push(vec![*w]),
        }
    }
    out
}

struct Line<'a> {
    label: &'a str,
    pts: Vec<(f64, f64)>,
    color: RGBColor,
    dashed: bool,
}

const MEASURED: RGBColor = RGBColor(20, 60, 200);
const DESIRED: RGBColor = RGBColor(220, 40, 30);
const ROTOR_COLORS: [RGBColor; 4] = [
    RGBColor(20, 60, 200),
    RGBColor(220, 40, 30),
    RGBColor(30, 150, 50),
    RGBColor(200, 130, 0),
];

/// Vertical event markers (time, label).
type Markers<'a> = &'a [(f64, &'a str)];

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    x_range: (f64, f64),
    lines: &[Line],
    markers: Markers,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let (x0, x1) = x_range;
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for l in lines {
        for p in l.pts.iter().filter(|p| p.0 >= x0 && p.0 <= x1) {
            lo = lo.min(p.1);
            hi = hi.max(p.1);
        }
    }
    if !lo.is_finite() {
        (lo, hi) = (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3 * hi.abs().max(1.0));
    let (y0, y1) = (lo - pad, hi + pad);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(58)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_desc)
        .label_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(draw_err)?;
    let window = |pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
        pts.iter()
            .copied()
            .filter(|p| p.0 >= x0 && p.0 <= x1)
            .collect()
    };
    for l in lines {
        // Solid lines 1 px: plotters' wide strokes overshoot on steep segments.
        let style = ShapeStyle::from(&l.color).stroke_width(if l.dashed { 2 } else { 1 });
        let pts = window(&l.pts);
        let mut first = true;
        for seg in segments(&pts, 0.05) {
            let anno = if l.dashed {
                chart
                    .draw_series(DashedLineSeries::new(seg, 8, 5, style))
                    .map_err(draw_err)?
            } else {
                chart
                    .draw_series(LineSeries::new(seg, style))
                    .map_err(draw_err)?
            };
            if first {
                let c = l.color;
                anno.label(l.label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
                first = false;
            }
        }
    }
    for (i, (t, label)) in markers.iter().enumerate() {
        if *t < x0 || *t > x1 {
            continue;
        }
        let marker = ShapeStyle::from(&BLACK).stroke_width(1);
        chart
            .draw_series(DashedLineSeries::new(
                vec![(*t, y0), (*t, y1)],
                4,
                4,
                marker,
            ))
            .map_err(draw_err)?;
        // Alternate left/right of the line so close events stay readable.
        let near_left = (*t - x0) < 0.08 * (x1 - x0);
        let pos = if i % 2 == 0 && !near_left {
            Pos::new(HPos::Right, VPos::Top)
        } else {
            Pos::new(HPos::Left, VPos::Top)
        };
        chart
            .draw_series(std::iter::once(Text::new(
                format!(" {label} "),
                (*t, y1),
                ("sans-serif", 15).into_font().color(&BLACK).pos(pos),
            )))
            .map_err(draw_err)?;
    }
    if !lines.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .label_font(("sans-serif", 14))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()
            .map_err(draw_err)?;
    }
    Ok(())
}

fn phase_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    rec: &Recording,
    x_range: (f64, f64),
    markers: Markers,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let (x0, x1) = x_range;
    let max_index = rec.phases.iter().map(|p| p.2).max().unwrap_or(1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption("mission phase (/phase)", ("sans-serif", 20))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(58)
        .build_cartesian_2d(x0..x1, 0.0..max_index + 1.0)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc("phase index")
        .label_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(draw_err)?;
    // Each phase's interval clipped to the window; its name where it starts
    // (or at the window's left edge).
    let mut steps: Vec<(f64, f64)> = Vec::new();
    let mut labels: Vec<(f64, &str, u64)> = Vec::new();
    for (i, (t, name, idx)) in rec.phases.iter().enumerate() {
        let end = rec.phases.get(i + 1).map_or(rec.end_s, |p| p.0);
        let (a, b) = (t.max(x0), end.min(x1));
        if a <= b {
            steps.push((a, *idx as f64));
            steps.push((b, *idx as f64));
            labels.push((a, name, *idx));
        }
    }
    chart
        .draw_series(LineSeries::new(
            steps,
            ShapeStyle::from(&MEASURED).stroke_width(3),
        ))
        .map_err(draw_err)?;
    for (t, name, idx) in labels {
        chart
            .draw_series(std::iter::once(Text::new(
                name.to_string(),
                (t, idx as f64 + 0.35),
                ("sans-serif", 15).into_font().color(&BLACK),
            )))
            .map_err(draw_err)?;
    }
    for (t, label) in markers.iter().filter(|m| m.0 >= x0 && m.0 <= x1) {
        chart
            .draw_series(DashedLineSeries::new(
                vec![(*t, 0.0), (*t, max_index + 1.0)],
                4,
                4,
                ShapeStyle::from(&BLACK).stroke_width(1),
            ))
            .map_err(draw_err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                label.to_string(),
                (*t, max_index + 1.0),
                ("sans-serif", 15).into_font().color(&BLACK),
            )))
            .map_err(draw_err)?;
    }
    Ok(())
}

/// Draws `rec` into a PNG at `output`.
pub fn draw(rec: &Recording, output: &Path, opts: &PlotOptions) -> Result<(), PlotError> {
    for required in ["/truth/flat", "/truth", "/control", "/tether"] {
        if rec.counts.get(required).copied().unwrap_or(0) == 0 {
            return Err(PlotError::Missing(required));
        }
    }
    load_font(opts.font.as_deref())?;
    let x0 = opts.from_s.unwrap_or(rec.start_s).max(rec.start_s);
    let x1 = opts.to_s.unwrap_or(rec.end_s).min(rec.end_s);
    if x1 <= x0 {
        return Err(PlotError::EmptyWindow(format!(
            "from {x0} s to {x1} s (the recording lasts {:.3} s)",
            rec.end_s
        )));
    }
    let xr = (x0, x1);
    let mut markers: Vec<(f64, &str)> = Vec::new();
    if let Some(t) = rec.motors_on_s {
        markers.push((t, "motors on"));
    }
    if let Some(t) = rec.liftoff_s {
        markers.push((t, "liftoff"));
    }
    if let Some(t) = rec.touchdown_s {
        markers.push((t, "t_L"));
    }
    if let Some(t) = rec.motors_off_s {
        markers.push((t, "t_G"));
    }
    let line = |label, name: &str, color, dashed| Line {
        label,
        pts: rec.get(name).to_vec(),
        color,
        dashed,
    };

    let root = BitMapBackend::new(output, opts.size).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (head, body) = root.split_vertically(50);
    let p = |k: &str| rec.params.get(k).map(String::as_str).unwrap_or("?");
    let legend = if rec.get("ref.phi_deg").is_empty() {
        "solid: true state (no reference recorded)"
    } else {
        "solid: true state, dashed: reference"
    };
    let title = format!(
        "incline: tethered run on a {}° slope (φ* = {:.1}°, ϑ_A* = {:.1}°), panels of Tognon et al. 2016 \
         Fig. 3; {legend}",
        p("slope_tilt_deg"),
        p("phi_star_deg").parse::<f64>().unwrap_or(f64::NAN),
        p("theta_a_star_deg").parse::<f64>().unwrap_or(f64::NAN),
    );
    head.titled(&title, ("sans-serif", 22)).map_err(draw_err)?;
    let areas = body.split_evenly((5, 2));

    panel(
        &areas[0],
        "φ (link elevation)",
        "[deg]",
        xr,
        &[
            line("φ", "phi_deg", MEASURED, false),
            line("φ_d", "ref.phi_deg", DESIRED, true),
        ],
        &markers,
    )?;
    panel(
        &areas[1],
        "dφ/dt",
        "[deg/s]",
        xr,
        &[
            line("dφ/dt", "phi_rate_dps", MEASURED, false),
            line("dφ_d/dt", "ref.phi_rate_dps", DESIRED, true),
        ],
        &markers,
    )?;
    panel(
        &areas[2],
        "δ (link azimuth)",
        "[deg]",
        xr,
        &[
            line("δ", "delta_deg", MEASURED, false),
            line("δ_d", "ref.delta_deg", DESIRED, true),
        ],
        &markers,
    )?;
    panel(
        &areas[3],
        "dδ/dt",
        "[deg/s]",
        xr,
        &[
            line("dδ/dt", "delta_rate_dps", MEASURED, false),
            line("dδ_d/dt", "ref.delta_rate_dps", DESIRED, true),
        ],
        &markers,
    )?;
    panel(
        &areas[4],
        "ϑ_A (attitude about y_A)",
        "[deg]",
        xr,
        &[
            line("ϑ_A", "theta_a_deg", MEASURED, false),
            line("ϑ_A,d", "ref.theta_a_deg", DESIRED, true),
        ],
        &markers,
    )?;
    panel(
        &areas[5],
        "ω (body angular velocity, true)",
        "[deg/s]",
        xr,
        &[
            line("ω_x", "omega_x_dps", ROTOR_COLORS[0], false),
            line("ω_y", "omega_y_dps", ROTOR_COLORS[1], false),
            line("ω_z", "omega_z_dps", ROTOR_COLORS[2], false),
        ],
        &markers,
    )?;
    panel(
        &areas[6],
        "rotor forces f_i = k_f w_i² (commanded)",
        "[N]",
        xr,
        &[
            line("f1", "f1_n", ROTOR_COLORS[0], false),
            line("f2", "f2_n", ROTOR_COLORS[1], false),
            line("f3", "f3_n", ROTOR_COLORS[2], false),
            line("f4", "f4_n", ROTOR_COLORS[3], false),
        ],
        &markers,
    )?;
    panel(
        &areas[7],
        "tether tension",
        "[N]",
        xr,
        &[
            line(
                "f_L (true)",
                "tension_true_n",
                RGBColor(150, 150, 150),
                false,
            ),
            line("f̂_L (estimated)", "tension_estimated_n", MEASURED, false),
            line("f_Ln (nominal)", "tension_nominal_n", DESIRED, true),
        ],
        &markers,
    )?;
    match rec.get("period_us").first() {
        Some(&(_, period_us)) => panel(
            &areas[8],
            &format!("sim loop wall time per {period_us:.0} µs control period (excl. recorder)"),
            "[µs]",
            xr,
            &[line("step wall time", "step_wall_us", MEASURED, false)],
            &markers,
        )?,
        None => panel(
            &areas[8],
            "IMU sample → motor command published (estimator + controller)",
            "[µs]",
            xr,
            &[line("latency", "cmd_latency_us", MEASURED, false)],
            &markers,
        )?,
    }
    phase_panel(&areas[9], rec, xr, &markers)?;
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Reads `input` and draws it into `output`; returns a one-line summary.
pub fn plot_file(input: &Path, output: &Path, opts: &PlotOptions) -> Result<String, PlotError> {
    let bytes = std::fs::read(input).map_err(|source| PlotError::Io {
        path: input.display().to_string(),
        source,
    })?;
    let rec = read_recording(&bytes)?;
    draw(&rec, output, opts)?;
    let fmt = |t: Option<f64>| t.map_or("none".to_string(), |t| format!("{t:.3} s"));
    Ok(format!(
        "{:.2} s, {} topics, touchdown t_L {}, motors off t_G {}",
        rec.end_s,
        rec.counts.len(),
        fmt(rec.touchdown_s),
        fmt(rec.motors_off_s)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_break_at_gaps_only() {
        let pts = [(0.0, 1.0), (0.002, 1.0), (0.5, 2.0), (0.502, 2.0)];
        let s = segments(&pts, 0.05);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].len(), 2);
        assert_eq!(s[1][0], (0.5, 2.0));
        assert!(segments(&[], 0.05).is_empty());
    }
}
