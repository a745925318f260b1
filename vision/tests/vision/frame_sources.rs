//! Frame sources on real files: image folders (order, looping, corrupt files), an MJPG AVI
//! written with OpenCV's own writer, a camera that is not there, and the serde `SourceSpec`.

use std::path::Path;

use kgrl_vision::source::{open_source, FrameSource, ImageFiles, SourceSpec, VideoSource};
use opencv::core::{Mat, Scalar, Size, Vector, CV_8UC3};
use opencv::prelude::*;
use opencv::{core, imgcodecs, videoio};

fn solid(width: i32, height: i32, value: f64) -> Mat {
    Mat::new_rows_cols_with_default(height, width, CV_8UC3, Scalar::all(value)).unwrap()
}

fn mean(img: &Mat) -> f64 {
    core::mean(img, &core::no_array()).unwrap()[0]
}

/// Blue channel of the top-left pixel (PNG is lossless: the value written).
fn pixel(img: &Mat) -> u8 {
    img.at_2d::<core::Vec3b>(0, 0).unwrap()[0]
}

fn write_png(dir: &Path, name: &str, img: &Mat) {
    assert!(imgcodecs::imwrite(dir.join(name), img, &Vector::new()).unwrap());
}

/// Three images of different size and brightness, written out of name order, plus files the
/// source must ignore.
fn image_folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_png(dir.path(), "frame_2.png", &solid(40, 30, 200.0));
    write_png(dir.path(), "frame_0.PNG", &solid(20, 10, 50.0));
    write_png(dir.path(), "frame_1.png", &solid(30, 20, 120.0));
    std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();
    std::fs::create_dir(dir.path().join("sub.png")).unwrap();
    dir
}

/// Frame contents as (width, top-left pixel, mean), and the indices and stamps, of `n` frames.
type Frames = (Vec<(i32, u8, f64)>, Vec<u64>, Vec<u64>);

fn read_n(src: &mut dyn FrameSource, n: usize) -> Frames {
    let (mut content, mut index, mut stamps) = (vec![], vec![], vec![]);
    for _ in 0..n {
        let f = src.next_frame().unwrap().expect("a frame");
        assert_eq!(f.image.typ(), CV_8UC3);
        content.push((f.image.cols(), pixel(&f.image), mean(&f.image)));
        index.push(f.index);
        stamps.push(f.stamp_ns);
    }
    (content, index, stamps)
}

#[test]
fn image_folder_is_read_in_name_order_then_ends() {
    let dir = image_folder();
    let before = kgrl_vision::source::now_ns();
    let mut src = ImageFiles::open(dir.path()).unwrap();
    assert_eq!(src.files().len(), 3);
    assert!(src.describe().contains("3 files"), "{}", src.describe());
    let (content, index, stamps) = read_n(&mut src, 3);
    let seen: Vec<(i32, u8)> = content.iter().map(|c| (c.0, c.1)).collect();
    assert_eq!(seen, vec![(20, 50), (30, 120), (40, 200)]);
    assert_eq!(index, vec![0, 1, 2]);
    assert!(stamps[0] >= before && stamps.windows(2).all(|w| w[0] <= w[1]), "{stamps:?}");
    assert!(stamps[2] <= kgrl_vision::source::now_ns());
    assert!(src.next_frame().unwrap().is_none());
    assert!(src.next_frame().unwrap().is_none(), "the stream stays ended");
}

#[test]
fn looping_restarts_and_keeps_counting() {
    let dir = image_folder();
    let mut src = ImageFiles::open(dir.path()).unwrap().looping(true);
    let (content, index, _) = read_n(&mut src, 7);
    let values: Vec<u8> = content.iter().map(|c| c.1).collect();
    assert_eq!(values, vec![50, 120, 200, 50, 120, 200, 50]);
    assert_eq!(index, (0..7).collect::<Vec<u64>>());
}

#[test]
fn single_file_gives_one_frame() {
    let dir = image_folder();
    let mut src = ImageFiles::open(dir.path().join("frame_1.png")).unwrap();
    let (content, _, _) = read_n(&mut src, 1);
    assert_eq!((content[0].0, content[0].1), (30, 120));
    assert!(src.next_frame().unwrap().is_none());
}

#[test]
fn corrupt_image_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_png(dir.path(), "a.png", &solid(8, 8, 10.0));
    std::fs::write(dir.path().join("b.png"), b"\x89PNG\r\n\x1a\n this is not a png at all").unwrap();
    write_png(dir.path(), "c.png", &solid(8, 8, 30.0));
    let mut src = ImageFiles::open(dir.path()).unwrap();
    assert_eq!(pixel(&src.next_frame().unwrap().unwrap().image), 10);
    let e = src.next_frame().unwrap_err().to_string();
    assert!(e.contains("b.png") && e.contains("cannot decode"), "{e}");
}

#[test]
fn empty_folder_and_missing_path_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("readme.md"), "no images here").unwrap();
    let e = ImageFiles::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains(&dir.path().display().to_string()) && e.contains("no images"), "{e}");
    let missing = dir.path().join("nope");
    let e = ImageFiles::open(&missing).unwrap_err().to_string();
    assert!(e.contains("nope") && e.contains("does not exist"), "{e}");
}

#[test]
fn mjpg_avi_gives_its_frames_then_ends() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clip.avi");
    let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
    let mut writer = videoio::VideoWriter::new_with_backend(
        &path,
        videoio::CAP_OPENCV_MJPEG,
        fourcc,
        10.0,
        Size::new(64, 48),
        true,
    )
    .unwrap();
    assert!(writer.is_opened().unwrap());
    let levels = [20.0, 60.0, 100.0, 140.0, 180.0];
    for v in levels {
        writer.write(&solid(64, 48, v)).unwrap();
    }
    writer.release().unwrap();

    let mut src = VideoSource::open(path.to_str().unwrap()).unwrap();
    assert!(!src.is_camera());
    assert!(src.describe().contains("clip.avi"), "{}", src.describe());
    let (content, index, stamps) = read_n(&mut src, 5);
    assert_eq!(index, vec![0, 1, 2, 3, 4]);
    assert!(stamps.windows(2).all(|w| w[0] <= w[1]));
    for ((w, _, m), v) in content.iter().zip(levels) {
        assert_eq!(*w, 64);
        assert!((m - v).abs() < 3.0, "frame mean {m}, written {v} (JPEG is lossy, not this lossy)");
    }
    assert!(src.next_frame().unwrap().is_none());
    assert!(src.next_frame().unwrap().is_none());
}

#[test]
fn absent_camera_and_file_are_named() {
    let e = VideoSource::open("/dev/video99").unwrap_err().to_string();
    assert!(e.contains("/dev/video99"), "{e}");
    let e = VideoSource::open("99").unwrap_err().to_string();
    assert!(e.contains("/dev/video99"), "{e}");
    let e = VideoSource::open("/tmp/definitely/not/here.mp4").unwrap_err().to_string();
    assert!(e.contains("/tmp/definitely/not/here.mp4") && e.contains("does not exist"), "{e}");
    let e = VideoSource::open("-3").unwrap_err().to_string();
    assert!(e.contains("-3"), "{e}");
    // Capture settings are for cameras.
    let dir = image_folder();
    let e = VideoSource::open_with(
        dir.path().join("frame_1.png").to_str().unwrap(),
        kgrl_vision::source::CaptureSettings { width: Some(640), ..Default::default() },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("cameras only"), "{e}");
}

#[test]
fn source_spec_deserialises_and_opens() {
    let spec: SourceSpec =
        toml::from_str("kind = \"images\"\npath = \"/data/run3\"\nlooping = true\n").unwrap();
    assert_eq!(spec, SourceSpec::Images { path: "/data/run3".into(), looping: true });
    let spec: SourceSpec = toml::from_str("kind = \"images\"\npath = \"x\"\n").unwrap();
    assert_eq!(spec, SourceSpec::Images { path: "x".into(), looping: false });
    let spec: SourceSpec = toml::from_str("kind = \"video\"\npath = \"clip.avi\"\n").unwrap();
    assert_eq!(spec, SourceSpec::Video { path: "clip.avi".into() });
    let spec: SourceSpec =
        toml::from_str("kind = \"v4l2\"\ndevice = 2\nwidth = 1280\nheight = 720\nfps = 30.0\n").unwrap();
    assert_eq!(
        spec,
        SourceSpec::V4l2 { device: "2".into(), width: Some(1280), height: Some(720), fps: Some(30.0) }
    );
    let spec: SourceSpec = serde_json::from_str(r#"{"kind": "v4l2", "device": "/dev/video0"}"#).unwrap();
    assert_eq!(spec, SourceSpec::V4l2 { device: "/dev/video0".into(), width: None, height: None, fps: None });
    let spec: SourceSpec = serde_yaml::from_str("kind: images\npath: a\nlooping: false\n").unwrap();
    assert_eq!(spec, SourceSpec::Images { path: "a".into(), looping: false });
    // Serialising and reading back gives the same spec.
    let text = toml::to_string(&spec).unwrap();
    assert_eq!(toml::from_str::<SourceSpec>(&text).unwrap(), spec);
    // Unknown kinds and misspelt fields are refused.
    assert!(toml::from_str::<SourceSpec>("kind = \"kinect\"\n").unwrap_err().to_string().contains("kinect"));
    assert!(toml::from_str::<SourceSpec>("kind = \"images\"\npath = \"x\"\nloop = true\n")
        .unwrap_err()
        .to_string()
        .contains("loop"));

    // open_source gives a working boxed source.
    let dir = image_folder();
    let mut src = open_source(&SourceSpec::Images { path: dir.path().into(), looping: false }).unwrap();
    assert!(src.describe().contains(&dir.path().display().to_string()));
    let (content, _, _) = read_n(src.as_mut(), 3);
    assert_eq!(content.iter().map(|c| c.0).collect::<Vec<_>>(), vec![20, 30, 40]);
    assert!(src.next_frame().unwrap().is_none());
    let e = open_source(&SourceSpec::V4l2 {
        device: "/dev/video99".into(),
        width: Some(640),
        height: None,
        fps: None,
    })
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("/dev/video99"), "{e}");
    let e = open_source(&SourceSpec::V4l2 { device: "webcam".into(), width: None, height: None, fps: None })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("webcam"), "{e}");
}
