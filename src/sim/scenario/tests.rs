use super::*;
use crate::batch::NoProgress;

/// One line, one vehicle, one run given by `run` (TOML keys of [[run]]).
fn tiny(run: &str) -> String {
    format!(
        "name = \"tiny\"\n[[line]]\nid = \"l1\"\nlength_m = 700.0\nspectrum = \"erri-low\"\nseed = 3\n\
         [[vehicle]]\nid = \"v1\"\npreset = \"e2\"\n\
         [[run]]\nline = \"l1\"\nvehicle = \"v1\"\nspeed_mps = 30.0\nsample_rate_hz = 50.0\n{run}\n"
    )
}

/// The one-line error of loading `text` from a file named demo.toml.
fn load_error(text: &str) -> String {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("demo.toml");
    std::fs::write(&p, text).unwrap();
    let e = Scenario::load(&p).unwrap_err().to_string();
    assert!(e.starts_with(&p.display().to_string()), "names the file: {e}");
    assert_eq!(e.lines().count(), 1, "one line: {e}");
    e
}

#[test]
fn every_shipped_scenario_passes_the_checks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios");
    let mut files = vec![];
    for dir in [root.clone(), root.join("eval")] {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "toml") {
                files.push(e.path());
            }
        }
    }
    assert!(files.len() >= 4, "{files:?}");
    for f in files {
        if let Err(e) = Scenario::load(&f) {
            panic!("{e}");
        }
    }
}

#[test]
fn calendar_dates_only() {
    for good in ["2026-01-01", "2024-02-29", "2000-02-29", "9999-12-31", "0001-01-01"] {
        assert!(is_calendar_date(good), "{good} refused");
    }
    for bad in [
        "2026/01/01",
        "2023-02-29",
        "1900-02-29",
        "2026-04-31",
        "2026-13-01",
        "2026-00-10",
        "2026-01-00",
        "0000-01-01",
        "2026-1-01",
        "2026-01-01 ",
        "+026-01-01",
        "",
    ] {
        assert!(!is_calendar_date(bad), "{bad:?} accepted");
    }
}

#[test]
fn ids_that_become_paths_are_refused_at_load_naming_file_and_field() {
    let cases = [
        (
            tiny("date = \"2026-12-01\"\nrun_id = \"../../../../pwn\""),
            "run 1: run_id `../../../../pwn`",
        ),
        (
            tiny("date = \"2026/01/01\""),
            "run 1: date `2026/01/01` is not a calendar date",
        ),
        (tiny("date = \"2026-02-30\""), "run 1: date `2026-02-30`"),
        (tiny("date = \"2026-12-01\"\nrun_id = \".hidden\""), "run_id `.hidden`"),
        (
            tiny("date = \"2026-12-01\"")
                .replace("id = \"l1\"", "id = \"..\"")
                .replace("line = \"l1\"", "line = \"..\""),
            "line 1: id `..`",
        ),
        (
            tiny("date = \"2026-12-01\"")
                .replace("id = \"v1\"", "id = \"a/b\"")
                .replace("vehicle = \"v1\"", "vehicle = \"a/b\""),
            "vehicle 1: id `a/b`",
        ),
    ];
    for (text, want) in cases {
        let e = load_error(&text);
        assert!(e.contains(want), "{want:?} not in {e}");
    }
    // two runs that would be written to one file
    let twice = tiny("date = \"2026-12-01\"\nrun_id = \"r\"")
        + "[[run]]\nline = \"l1\"\nvehicle = \"v1\"\ndate = \"2026-12-01\"\nrun_id = \"r\"\nspeed_mps = 20.0\n";
    assert!(load_error(&twice).contains("run 2 (`r`): a second run"));
    // a schedule's nights are dates too
    let sched = tiny("date = \"2026-12-01\"")
        + "[schedule]\nnights = [\"2026-12-02\", \"yesterday\"]\nspeed_mps = [20.0, 25.0]\nseed = 1\n";
    assert!(load_error(&sched).contains("schedule: night `yesterday`"));
    // a syntax error is one line with its place
    let e = load_error("name = \"x\"\n[[line]\n");
    assert!(e.contains("line 2"), "{e}");
}

#[test]
fn run_values_out_of_range_are_refused_at_load() {
    let cases = [
        ("speed_mps = 1e-9", "speed_mps: 0.000000001 m/s is outside 0.5..150"),
        (
            "sample_rate_hz = 1e9",
            "sample_rate_hz: 1000000000 Hz is outside 1..5000",
        ),
        ("speed_mps = 1e6", "speed_mps: 1000000 m/s is outside"),
        // 620 m at 150 m/s and 20 Hz: 83 samples
        ("speed_mps = 150.0\nsample_rate_hz = 20.0", "at least 200 are needed"),
        ("length_m = 1000.0", "line `l1` covers 0 to 700 m"),
        ("noise_ug_rthz = -1.0", "noise_ug_rthz"),
        ("extra_mass_kg = 1e9", "added mass"),
        ("odometry_scale_error = 2.0", "odometry_scale_error"),
    ];
    for (set, want) in cases {
        // the case's keys replace the defaults of `tiny`
        let mut text = tiny(&format!("date = \"2026-12-01\"\n{set}"));
        for key in ["speed_mps", "sample_rate_hz"] {
            if set.contains(key) {
                let default = text.find(&format!("\n{key} = ")).unwrap();
                let end = text[default + 1..].find('\n').unwrap() + default + 1;
                text.replace_range(default..end, "");
            }
        }
        let e = load_error(&text);
        assert!(
            e.contains("run 1 (`run-0001`)") && e.contains(want),
            "{want:?} not in {e}"
        );
    }
    // a schedule: passengers beyond the mass range, speeds swapped
    let sched = |s: &str| tiny("date = \"2026-12-01\"") + "[schedule]\nnights = [\"2026-12-02\"]\nseed = 1\n" + s;
    assert!(load_error(&sched("speed_mps = [20.0, 25.0]\npassengers = [0, 5000]\n")).contains("passengers"));
    assert!(load_error(&sched("speed_mps = [25.0, 20.0]\n")).contains("lowest first"));
    assert!(load_error(&sched("speed_mps = [20.0, 25.0]\nruns_per_night = 1000000\n")).contains("runs_per_night"));
}

#[test]
fn a_fleet_is_written_only_into_a_new_empty_or_own_folder() {
    let d = tempfile::tempdir().unwrap();
    let s = Scenario::from_toml(&tiny("date = \"2026-12-01\"")).unwrap();
    // someone's folder: refused before anything is written
    let theirs = d.path().join("theirs");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("thesis.pdf"), "precious").unwrap();
    let e = generate(&s, &theirs, &NoProgress).unwrap_err();
    assert!(matches!(e, ScenarioError::Output(OutputError::NotOurs { .. })), "{e}");
    assert!(e.to_string().contains("_scenario.json"), "{e}");
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
    // a fleet of an older version (no marker) is accepted; a stray file is not
    let old = d.path().join("old");
    std::fs::create_dir_all(old.join("line=l1/date=2026-12-01/vehicle=v1")).unwrap();
    std::fs::create_dir_all(old.join("_tracks")).unwrap();
    std::fs::write(old.join("_lines.json"), "{}").unwrap();
    assert!(check_ours(&old, FolderKind::Fleet).is_ok());
    std::fs::write(old.join("notes.txt"), "mine").unwrap();
    assert!(check_ours(&old, FolderKind::Fleet).is_err());
    // only hidden files and underscored names, no partition: not a fleet
    let bare = d.path().join("bare");
    std::fs::create_dir_all(bare.join("_tracks")).unwrap();
    assert!(check_ours(&bare, FolderKind::Fleet).is_err());
    // a new folder gets the marker and the recording; writing again is accepted
    let fleet = d.path().join("fleet");
    let gen = generate(&s, &fleet, &NoProgress).unwrap();
    assert_eq!(gen.recordings.len(), 1);
    let marker: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fleet.join("_scenario.json")).unwrap()).unwrap();
    assert_eq!(marker["format"], FLEET_FORMAT);
    assert_eq!(marker["scenario"], "tiny");
    assert_eq!(marker["definition"]["run"][0]["line"], "l1");
    std::fs::write(fleet.join("notes.txt"), "a file of the user's, in our fleet").unwrap();
    assert!(generate(&s, &fleet, &NoProgress).is_ok());
}

#[test]
fn a_scenario_edited_in_code_is_checked_again_before_writing() {
    let d = tempfile::tempdir().unwrap();
    let mut s = Scenario::from_toml(&tiny("date = \"2026-12-01\"")).unwrap();
    s.runs[0].run_id = Some("../../pwn".into());
    let e = generate(&s, &d.path().join("fleet"), &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("run_id `../../pwn`"), "{e}");
    assert!(!d.path().join("fleet").exists());
    assert!(simulate_runs(&s, &|_| true, &NoProgress).is_err());
}

/// Every file under `dir` by its path below `dir`, with its bytes.
fn listing(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_path_buf();
                files.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    files
}

#[test]
fn a_scenario_gives_the_same_bytes_on_one_thread_and_on_two() {
    // Two lines and two cars: four scheduled runs that rayon spreads over the
    // threads in a different order each time; every run is seeded by itself.
    let text = "name = \"threads\"\n\
        [[line]]\nid = \"a\"\nlength_m = 700.0\nspectrum = \"fra6\"\nseed = 3\n\
        [[line]]\nid = \"b\"\nlength_m = 700.0\nspectrum = \"fra6\"\nseed = 4\n\
        [[vehicle]]\nid = \"v1\"\npreset = \"e2\"\n\
        [[vehicle]]\nid = \"v2\"\npreset = \"e2\"\n\
        [schedule]\nnights = [\"2026-12-01\"]\nspeed_mps = [22.0, 30.0]\nspeed_variation = 0.1\n\
        passengers = [10, 110]\nsample_rate_hz = 50.0\nnoise_ug_rthz = 50.0\n\
        odometry_scale_error = 0.002\nodometry_jitter_m = 0.3\nseed = 18\n";
    let s = Scenario::from_toml(text).unwrap();
    let build = |threads: usize| {
        let d = tempfile::tempdir().unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let g = pool.install(|| generate(&s, d.path(), &NoProgress)).unwrap();
        assert_eq!(g.recordings.len(), 4);
        (listing(d.path()), d)
    };
    let (one, _d1) = build(1);
    let (two, _d2) = build(2);
    assert_eq!(one.keys().collect::<Vec<_>>(), two.keys().collect::<Vec<_>>());
    for (path, bytes) in &one {
        assert!(
            two[path] == *bytes,
            "{} differs between 1 and 2 threads",
            path.display()
        );
    }
}

#[test]
fn ensure_fleet_builds_once_reuses_the_finished_fleet_and_refuses_other_folders() {
    let s = Scenario::from_toml(&tiny("date = \"2026-01-01\"")).unwrap();
    let d = tempfile::tempdir().unwrap();
    let refused = |dir: &Path, s: &Scenario| match ensure_fleet(s, dir, &NoProgress) {
        Err(e @ ScenarioError::NotFinished { .. }) => {
            assert!(e.to_string().starts_with(&dir.display().to_string()), "{e}");
        }
        other => panic!("{}: expected a refusal, got {other:?}", dir.display()),
    };
    // someone else's folder: refused and left as it was
    let foreign = d.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    refused(&foreign, &s);
    assert_eq!(
        listing(&foreign),
        BTreeMap::from([("notes.txt".into(), b"mine".to_vec())])
    );
    // a new folder: simulated, with the finished file
    let fleet = d.path().join("fleet");
    let g = ensure_fleet(&s, &fleet, &NoProgress).unwrap().expect("built");
    assert_eq!(g.recordings.len(), 1);
    let built = listing(&fleet);
    assert!(built.contains_key(Path::new(FLEET_FINISHED)), "{:?}", built.keys());
    // again: kept as it is, nothing simulated or written
    assert!(ensure_fleet(&s, &fleet, &NoProgress).unwrap().is_none());
    assert_eq!(listing(&fleet), built);
    // a finished fleet of another scenario is not this one
    refused(
        &fleet,
        &Scenario::from_toml(&tiny("date = \"2026-01-01\"\nseed = 5")).unwrap(),
    );
    // an interrupted build (marker written, finished file not) is refused
    std::fs::remove_file(fleet.join(FLEET_FINISHED)).unwrap();
    refused(&fleet, &s);
    assert_eq!(listing(&fleet).len(), built.len() - 1);
}

/// Runs name their direction and track: a decreasing run starts near the
/// line's end by default and its stretch is checked against the line; an
/// unknown direction or an unsafe track name is refused in one line; a
/// run on track 2 is drawn on irregularities of its own.
#[test]
fn runs_take_a_direction_and_a_track() {
    let s = Scenario::from_toml(&tiny(
        "date = \"2026-01-01\"\ndirection = \"decreasing\"\ntrack = \"2\"",
    ))
    .unwrap();
    let r = &s.all_runs()[0];
    let cfg = run_config(&s, r, &s.vehicles[0]);
    assert_eq!((cfg.start_m, cfg.length_m), (650.0, 620.0));
    assert_eq!(cfg.track.as_deref(), Some("2"));
    let line = &s.lines[0];
    let (t1, t2) = (s.track_of(line, "1", 0).unwrap(), s.track_of(line, "2", 0).unwrap());
    assert_eq!(t1.vert_left, s.track(line, 0).unwrap().vert_left);
    assert_ne!(t1.vert_left, t2.vert_left);
    let e = load_error(&tiny("date = \"2026-01-01\"\ndirection = \"sideways\""));
    assert!(e.contains("direction `sideways`"), "{e}");
    let e = load_error(&tiny("date = \"2026-01-01\"\ntrack = \"../2\""));
    assert!(e.contains("track"), "{e}");
    let e = load_error(&tiny(
        "date = \"2026-01-01\"\ndirection = \"decreasing\"\nstart_m = 600.0\nlength_m = 650.0",
    ));
    assert!(e.contains("covers 0 to 700"), "{e}");
}

/// A schedule's `directions` are taken in turn by a vehicle's runs of a
/// night on a line, both over the same stretch.
#[test]
fn a_schedule_draws_the_directions_in_turn() {
    let text = "name = \"s\"\n[[line]]\nid = \"l1\"\nlength_m = 900.0\nspectrum = \"erri-low\"\nseed = 3\n\
                [[vehicle]]\nid = \"v1\"\npreset = \"e2\"\n\
                [schedule]\nnights = [\"2026-01-01\"]\nruns_per_night = 3\nspeed_mps = [20.0, 25.0]\n\
                directions = [\"increasing\", \"decreasing\"]\nseed = 1\n";
    let s = Scenario::from_toml(text).unwrap();
    let runs = s.all_runs();
    let dirs: Vec<&str> = runs.iter().map(|r| r.direction.as_str()).collect();
    assert_eq!(dirs, ["increasing", "decreasing", "increasing"]);
    assert_eq!(runs[1].start_m, Some(850.0));
    let p = runs[1].speed_points.as_ref().unwrap();
    assert!(
        p.windows(2).all(|w| w[1][0] < w[0][0]) && p[p.len() - 1][0] == 30.0,
        "{p:?}"
    );
    let recs = simulate_runs(&s, &|_| true, &NoProgress).unwrap();
    let down = &recs[1].1;
    assert_eq!(down.meta.direction, "decreasing");
    assert!(down.x[0] > down.x[down.len() - 1]);
    let bad = text.replace("[\"increasing\", \"decreasing\"]", "[]");
    assert!(Scenario::from_toml(&bad)
        .unwrap_err()
        .to_string()
        .contains("directions is empty"));
}

#[test]
fn a_bad_curve_is_refused_naming_the_line_the_curve_and_the_field() {
    let curve = |radius: f64, start: f64| {
        format!("[[line.curve]]\nstart_m = {start}\ntransition_m = 50.0\narc_m = 100.0\nradius_m = {radius}\ncant_mm = 80.0\n")
    };
    // the curves belong to the line: they go right after its keys
    let with = |curves: &str| tiny("date = \"2026-12-01\"").replacen("seed = 3\n", &format!("seed = 3\n{curves}"), 1);
    let e = load_error(&with(&curve(90.0, 100.0)));
    assert!(e.contains("line `l1`: curve 1: radius_m = 90"), "{e}");
    let e = load_error(&with(&(curve(600.0, 100.0) + &curve(-800.0, 250.0))));
    assert!(e.contains("curve 2: starts at 250"), "{e}");
    let e = load_error(&with(&curve(600.0, 600.0)));
    assert!(e.contains("outside the line"), "{e}");
}
