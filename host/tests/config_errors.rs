//! The pipeline configuration: the shipped example is the defaults, and every class of bad
//! value gives an error that names the key and says how to fix it.

use std::path::Path;

use transgrasp::config::{ConfigError, DEFAULT_TOML, EXAMPLE_PATH, PipelineConfig};

fn error_of(text: &str) -> ConfigError {
    match PipelineConfig::from_toml_str(text, "test.toml") {
        Ok(cfg) => panic!("accepted a bad configuration: {cfg:?}\n{text}"),
        Err(e) => e,
    }
}

/// The error names `key` (as a TOML key path) and the file, and carries a fix.
fn names_key(text: &str, key: &str, fix_word: &str) {
    let e = error_of(text);
    let msg = e.to_string();
    assert_eq!(e.key(), Some(key), "{msg}");
    assert!(msg.contains(&format!("`{key}`")), "{msg}");
    assert!(msg.starts_with("test.toml: "), "{msg}");
    assert!(msg.contains(fix_word), "fix `{fix_word}` missing in: {msg}");
}

#[test]
fn the_shipped_example_file_parses_to_the_defaults() {
    let on_disk = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(EXAMPLE_PATH),
    )
    .unwrap();
    assert_eq!(on_disk, DEFAULT_TOML);
    let cfg = PipelineConfig::from_toml_str(&on_disk, EXAMPLE_PATH).unwrap();
    assert_eq!(cfg, PipelineConfig::default());
    assert_eq!(PipelineConfig::load(None).unwrap(), cfg);
    // Partial files keep the other defaults.
    let cfg = PipelineConfig::from_toml_str("gripper = \"jaco2-2f\"\n[refine]\nsteps = 4\n", "t")
        .unwrap();
    assert_eq!(cfg.gripper_spec().unwrap().name, "jaco2-2f");
    assert_eq!(cfg.refine.steps, 4);
    assert_eq!(cfg.grasps, PipelineConfig::default().grasps);
    // No moment preference: TOML's infinity.
    let cfg = PipelineConfig::from_toml_str("[grasps]\nmax_moment_nm = inf\n", "t").unwrap();
    assert_eq!(cfg.grasps.max_moment_nm, f32::INFINITY);
}

#[test]
fn out_of_range_values_name_their_key_and_the_fix() {
    names_key("[grasps]\ncandidates = 0\n", "grasps.candidates", "1 to 256");
    names_key("[grasps]\ncandidates = 1000\n", "grasps.candidates", "1 to 256");
    names_key("[grasps]\ncandidates = 10\ntop = 11\n", "grasps.top", "1 to grasps.candidates");
    names_key("[grasps]\ndensity_kg_m3 = 0.0\n", "grasps.density_kg_m3", "water 1000");
    names_key("[grasps]\ndensity_kg_m3 = nan\n", "grasps.density_kg_m3", "ceramic 2400");
    names_key("[grasps]\nmax_moment_nm = -0.1\n", "grasps.max_moment_nm", "inf turns it off");
    names_key("[refine]\nsteps = 5000\n", "refine.steps", "the paper uses 10");
    names_key("[refine]\nlearning_rate = -0.1\n", "refine.learning_rate", "1e-3");
    names_key("[refine]\nlearning_rate = 5.0\n", "refine.learning_rate", "at most 1");
    names_key("[refine]\nopening_margin = -0.01\n", "refine.opening_margin", "metres");
    names_key("[refine.weights]\ntouch = -20.0\n", "refine.weights.touch", "zero or positive");
    names_key(
        "[refine.weights]\nanti = 0.0\ntouch = 0.0\ncollision = 0.0\n",
        "refine.weights",
        "positive weight",
    );
    names_key("[camera]\ndistance = [1.0, 0.5]\n", "camera.distance", "low <= high");
    names_key("[camera]\nelevation_deg = [5.0, 95.0]\n", "camera.elevation_deg", "89");
    names_key("[camera]\nflying_pixels = 1.5\n", "camera.flying_pixels", "from 0 to 1");
    names_key(
        "[camera]\nnoise = \"none\"\nflying_pixels = 0.3\n",
        "camera.flying_pixels",
        "realsense",
    );
    names_key(
        "[camera.intrinsics]\nwidth = 640\nheight = 480\nfx = 615.0\nfy = 615.0\ncx = -3.0\ncy = 240.0\n",
        "camera.intrinsics.cx",
        "principal point",
    );
    names_key(
        "[camera.intrinsics]\nwidth = 0\nheight = 480\nfx = 615.0\nfy = 615.0\ncx = 3.0\ncy = 240.0\n",
        "camera.intrinsics.width",
        "image size",
    );
    names_key(
        "[camera.intrinsics]\nwidth = 640\nheight = 480\nfx = 0.0\nfy = 615.0\ncx = 3.0\ncy = 240.0\n",
        "camera.intrinsics.fx",
        "calibration",
    );
    names_key("[link]\nmode = \"serial\"\n", "link.port", "/dev/ttyUSB0");
    names_key("[link]\nheartbeat_ms = 300\n", "link.heartbeat_ms", "watchdog");
    names_key("[link]\ntimeout_ms = 0\n", "link.timeout_ms", "600000");
    names_key("[link]\nbaud = 0\n", "link.baud", "115200");
    names_key("[bus]\ntransport = \"can\"\n", "bus.device", "can0");
    names_key("[bus]\nrequest_timeout_ms = 250\n", "bus.request_timeout_ms", "249");
    names_key("gripper = \"\"\n", "gripper", "preset");
    names_key("gripper = \"no-such-gripper.toml\"\n", "gripper", "franka, jaco2-2f");
}

#[test]
fn schema_errors_name_the_key_and_point_at_the_example() {
    // A typo in a key.
    let msg = error_of("[grasps]\ncandidatez = 10\n").to_string();
    assert!(msg.contains("unknown field `candidatez`") && msg.contains(EXAMPLE_PATH), "{msg}");
    // A typo in a section.
    let msg = error_of("[refin]\nsteps = 10\n").to_string();
    assert!(msg.contains("unknown field `refin`"), "{msg}");
    // A wrong type.
    let msg = error_of("[refine]\nsteps = \"ten\"\n").to_string();
    assert!(msg.contains("steps") && msg.contains("invalid type"), "{msg}");
    // An unknown choice lists the allowed ones.
    let msg = error_of("[link]\nmode = \"usb\"\n").to_string();
    assert!(msg.contains("unknown variant `usb`") && msg.contains("in-process"), "{msg}");
    // Custom intrinsics need all six keys.
    let msg = error_of("[camera.intrinsics]\nwidth = 640\n").to_string();
    assert!(msg.contains("missing field"), "{msg}");
    // Not TOML.
    let msg = error_of("grasps = [\n").to_string();
    assert!(msg.starts_with("test.toml: "), "{msg}");
}

#[test]
fn a_missing_file_says_which_and_where_the_example_is() {
    let e = PipelineConfig::load(Some(Path::new("/no/such/config.toml"))).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("/no/such/config.toml") && msg.contains(EXAMPLE_PATH), "{msg}");
}

#[test]
fn conversions_use_the_values_given() {
    let cfg = PipelineConfig::from_toml_str(
        "[camera]\nnoise = \"none\"\ntable = false\ndistance = [0.7, 0.7]\n\
         [camera.intrinsics]\nwidth = 320\nheight = 240\nfx = 300.0\nfy = 301.0\ncx = 160.0\ncy = 120.0\n\
         [grasps]\ncandidates = 20\ntop = 3\n[refine]\nsteps = 2\nlearning_rate = 0.002\n\
         reg_norm = \"squared\"\ncollision = \"sum\"\n",
        "t",
    )
    .unwrap();
    let r = cfg.render_options();
    assert_eq!((r.intrinsics.width, r.intrinsics.fy), (320, 301.0));
    assert_eq!(r.camera_name, "custom");
    assert!(!r.table);
    assert_eq!(r.views.distance, [0.7, 0.7]);
    let rc = cfg.refine_config(5);
    assert_eq!((rc.steps, rc.learning_rate, rc.seed), (2, 0.002, 5));
    assert_eq!(rc.reg_norm, transgrasp_onboard::refine::RegNorm::Squared);
    assert_eq!(rc.collision_reduction, transgrasp_onboard::refine::CollisionReduction::Sum);
    assert!(rc.validate().is_ok());
}
