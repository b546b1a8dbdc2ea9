//! `fleetgeom bench --scale-fleet DIR`: a folder that is not empty and not
//! the finished scale fleet is refused before any work, left as it was, and
//! no results file is written. (Building the fleet itself takes minutes and
//! is covered in the library by `ensure_fleet`'s test.)

use std::process::Command;

#[test]
fn scale_fleet_refuses_a_foreign_folder_and_leaves_it_alone() {
    let d = tempfile::tempdir().unwrap();
    let foreign = d.path().join("photos");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("holiday.jpg"), b"not a fleet").unwrap();
    let bank = d.path().join("bank");
    std::fs::create_dir(&bank).unwrap();
    let json = d.path().join("bench.json");
    let out = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .env_remove("FLEETGEOM_LOG")
        .args(["bench", "--device", "cpu", "--scale-fleet"])
        .arg(&foreign)
        .arg("--bank")
        .arg(&bank)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains(&foreign.display().to_string()) && errors[0].contains("not a finished `scale` fleet"),
        "{stderr}"
    );
    let left: Vec<_> = std::fs::read_dir(&foreign)
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(left, ["holiday.jpg"]);
    assert_eq!(std::fs::read(foreign.join("holiday.jpg")).unwrap(), b"not a fleet");
    assert!(!json.exists(), "no results file");
}
