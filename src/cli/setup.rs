//! Process setup before any command runs: logs, the Vulkan loader's
//! runtime folder, and the panic hook that turns a bug into one line.

use super::one_line;

/// Mesa's Vulkan drivers complain on stderr when XDG_RUNTIME_DIR is unset
/// (as on servers and in CI); give them a private one before any thread starts.
pub fn quiet_vulkan_loader() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("fleetgeom-runtime-{user}"));
    #[cfg(unix)]
    let made = {
        use std::os::unix::fs::DirBuilderExt;
        std::fs::DirBuilder::new()
            .mode(0o700)
            .recursive(true)
            .create(&dir)
            .is_ok()
    };
    #[cfg(not(unix))]
    let made = std::fs::create_dir_all(&dir).is_ok();
    if made {
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}

/// Logs at the level `-v` asks for. A client of a cluster (`--cluster`)
/// hears of a failed job through its error line; Ballista's own log lines
/// are for its processes (`cluster scheduler|executor`), so on a client
/// they show from `-v` only.
pub fn init_logs(verbose: u8, cluster_process: bool) {
    let level = match (verbose, cluster_process) {
        (0, true) => "warn",
        (0, false) => "warn,ballista=off,ballista_core=off,ballista_scheduler=off,ballista_executor=off",
        (1, _) => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("FLEETGEOM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .init();
}

/// A panic prints one line starting `internal error:` (the first panic only:
/// rayon re-raises a worker's panic on the calling thread, which would print
/// it twice).
pub fn panic_hook() {
    static PANICKED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    std::panic::set_hook(Box::new(|info| {
        if PANICKED.swap(true, std::sync::atomic::Ordering::SeqCst) {
            return;
        }
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        eprintln!(
            "internal error: {}{at} (a bug in fleetgeom; please report it)",
            one_line(&msg)
        );
    }));
}
