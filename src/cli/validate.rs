//! `fleetgeom validate`: score a model on recordings with truth (thesis 3.4).

use super::progress::Bars;
use super::{check_range, report_failures, usage, DeviceArg, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::batch::{expand_paths, run_each};
use fleetgeom::data::footprint::check_held_together;
use fleetgeom::data::outputs::{check_distinct, Inputs};
use fleetgeom::data::{read_recording, Projection};
use fleetgeom::ident::limits::validate_bytes;
use fleetgeom::ident::{Model, Output};
use std::path::PathBuf;

#[derive(Args)]
pub struct ValidateArgs {
    /// Model file.
    #[arg(long)]
    model: PathBuf,
    /// Recordings with truth columns, or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Validation window start, chainage m.
    #[arg(long)]
    from: Option<f64>,
    /// Validation window end, chainage m.
    #[arg(long)]
    to: Option<f64>,
    /// Warning slot, s at the data's mean speed (thesis: 0.25 s).
    #[arg(long, default_value_t = 0.25)]
    slot_s: f64,
    /// Warning threshold for one output, e.g. --threshold I_e=1.5 (defaults: lateral 3, vertical 5, level 1 mm).
    #[arg(long = "threshold", value_name = "OUTPUT=MM")]
    thresholds: Vec<String>,
    /// Grey-zone margin of the warning test, a fraction of each threshold (0 < F < 1): recall is also given for slots whose true peak is at least (1 + F) x threshold, false warnings for slots under (1 - F) x threshold.
    #[arg(long, value_name = "F", default_value_t = fleetgeom::assess::warning::DEFAULT_GREY_MARGIN)]
    grey_margin: f64,
    /// Report file (JSON, keys as in the README).
    #[arg(long)]
    json: PathBuf,
    /// Optional HTML report with plots and warning tables.
    #[arg(long)]
    html: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn run(a: ValidateArgs, g: &Globals) -> Result<()> {
    use fleetgeom::assess::report::thesis_comparison;
    use fleetgeom::assess::validate::{validate_with_grey_margin, ValidateConfig};
    let found = expand_paths(&a.data);
    let paths = found.files;
    let inputs = Inputs::new(a.data.iter().chain(&paths).chain([&a.model]).map(PathBuf::as_path));
    inputs.check_file(&a.json)?;
    if let Some(h) = &a.html {
        inputs.check_file(h)?;
        check_distinct(&[
            (PathBuf::from("--json"), a.json.clone()),
            (PathBuf::from("--html"), h.clone()),
        ])?;
    }
    for (flag, v) in [("--from", a.from), ("--to", a.to)] {
        if let Some(v) = v {
            check_range(flag, v, -1e9, 1e9, " m")?;
        }
    }
    if let (Some(f), Some(t)) = (a.from, a.to) {
        if t <= f {
            usage!("--from {f} --to {t}: the window is empty (need --from < --to)");
        }
    }
    check_range("--slot-s", a.slot_s, 0.01, 60.0, " s")?;
    if !(a.grey_margin > 0.0 && a.grey_margin < 1.0) {
        usage!(
            "--grey-margin {}: must be a fraction between 0 and 1 (exclusive), e.g. 0.2",
            a.grey_margin
        );
    }
    let model = Model::load(&a.model)?;
    // every recording is held at once: checked on their footers first
    check_held_together(&paths, "validate", g.memory_limit, validate_bytes)?;
    let (ok, mut failed) = run_each(&paths, "reading", &Bars::new(g.quiet), |p| {
        read_recording(p, Projection::All)
    });
    failed.splice(0..0, found.skipped);
    report_failures(&failed, ok.len())?;
    let recs: Vec<(String, fleetgeom::data::Recording)> =
        ok.into_iter().map(|(p, r)| (p.display().to_string(), r)).collect();
    let mut thresholds = std::collections::BTreeMap::new();
    for t in &a.thresholds {
        let Some((k, v)) = t.split_once('=') else {
            usage!("--threshold `{t}`: expected OUTPUT=MM, e.g. I_e=1.5");
        };
        let Ok(mm) = v.trim().parse::<f64>() else {
            usage!("--threshold `{t}`: `{v}` is not a number");
        };
        if !(mm > 0.0 && mm.is_finite()) {
            usage!("--threshold `{t}`: the threshold must be a positive number of mm");
        }
        let output = match Output::parse(k) {
            Ok(o) => o,
            Err(e) => usage!("--threshold `{t}`: {e}"),
        };
        thresholds.insert(output, mm);
    }
    let cfg = ValidateConfig {
        from_m: a.from,
        to_m: a.to,
        slot_s: a.slot_s,
        thresholds_mm: thresholds,
    };
    let backend = a.device.open()?;
    let (report, series) = validate_with_grey_margin(
        &model,
        &a.model.display().to_string(),
        &recs,
        &cfg,
        a.grey_margin,
        backend.as_ref(),
    )?;
    let json = serde_json::to_string_pretty(&report)?;
    fleetgeom::data::table::write_bytes_atomic(&a.json, json.as_bytes())?;
    print!("{}", thesis_comparison(&report));
    println!("wrote {}", a.json.display());
    if let Some(h) = &a.html {
        let page = fleetgeom::report::html::validation_html(&report, &series);
        fleetgeom::data::table::write_bytes_atomic(h, page.as_bytes())?;
        println!("wrote {}", h.display());
    }
    Ok(())
}
