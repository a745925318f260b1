//! Printed calibration boards: what they are ([`BoardSpec`]), how they are found in an image
//! ([`BoardDetector`]), the pose stage that uses one as the target ([`BoardEstimator`]), and a
//! synthetic camera that views one at a known pose ([`render_board_view`]).
//!
//! Three kinds, written as `vision calibrate --pattern` and `vision.toml`'s `board` take them:
//!
//! * `chessboard:COLSxROWS:SQUARE_M`: `COLS × ROWS` **inner corners**, as OpenCV counts them
//!   (`findChessboardCorners` + `cornerSubPix`). The whole board must be in view. Board frame:
//!   origin at the first inner corner, `x` along a row, `y` down the columns, `z = 0` on the
//!   board (OpenCV's sample's convention, so its per-view extrinsics compare as they are).
//! * `charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT`: `COLS × ROWS` **squares** with ArUco markers of
//!   side `MARKER_M` in the white ones, from OpenCV's predefined dictionary `DICT` (e.g.
//!   `DICT_5X5_100`). Its inner corners are found from the markers (`detectMarkers` →
//!   `interpolateCornersCharuco`), so a partly hidden board still gives a pose.
//! * `aruco-grid:COLSxROWS:MARKER_M:SEPARATION_M:DICT[:FIRST_ID]`: a grid of markers
//!   (`GridBoard`); every marker's 4 corners are points.
//!
//! For ChArUco and ArUco boards the frame is OpenCV's `aruco` module's (4.6: origin at the
//! board's bottom-left corner, `z` out of the board). Lengths are metres, pixels are pixels.

use std::fmt;
use std::str::FromStr;

use nalgebra::{DMatrix, Isometry3, Matrix3, Matrix6};
use opencv::core::{self, Mat, Point2f, Point3f, Ptr, Rect, Scalar, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{aruco, calib3d, imgproc};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::covariance::ros_covariance_from_rvec_tvec;
use crate::estimator::{reprojection_statistics, CameraEstimate, PoseEstimator};
use crate::pnp::{solve_pose, PnpSolver};
use crate::VisionError;

/// OpenCV's predefined ArUco dictionaries (`cv::aruco::PREDEFINED_DICTIONARY_NAME`, whose value
/// is the index here).
const DICTIONARIES: [&str; 21] = [
    "DICT_4X4_50",
    "DICT_4X4_100",
    "DICT_4X4_250",
    "DICT_4X4_1000",
    "DICT_5X5_50",
    "DICT_5X5_100",
    "DICT_5X5_250",
    "DICT_5X5_1000",
    "DICT_6X6_50",
    "DICT_6X6_100",
    "DICT_6X6_250",
    "DICT_6X6_1000",
    "DICT_7X7_50",
    "DICT_7X7_100",
    "DICT_7X7_250",
    "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL",
    "DICT_APRILTAG_16h5",
    "DICT_APRILTAG_25h9",
    "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11",
];

/// How many markers each dictionary holds (the number after the last `_`, or OpenCV's size).
fn dictionary_size(index: usize) -> i32 {
    match DICTIONARIES[index] {
        "DICT_ARUCO_ORIGINAL" => 1024,
        "DICT_APRILTAG_16h5" => 30,
        "DICT_APRILTAG_25h9" => 35,
        "DICT_APRILTAG_36h10" => 2320,
        "DICT_APRILTAG_36h11" => 587,
        name => name.rsplit('_').next().and_then(|n| n.parse().ok()).unwrap_or(0),
    }
}

/// One of OpenCV's predefined ArUco dictionaries, by its OpenCV name (`DICT_5X5_100`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArucoDictionary(u8);

impl ArucoDictionary {
    pub fn name(&self) -> &'static str {
        DICTIONARIES[self.0 as usize]
    }

    /// Markers in the dictionary (ids `0 .. size`).
    pub fn size(&self) -> i32 {
        dictionary_size(self.0 as usize)
    }

    fn load(&self) -> Result<Ptr<aruco::Dictionary>, VisionError> {
        Ok(aruco::get_predefined_dictionary_i32(self.0 as i32)?)
    }
}

impl FromStr for ArucoDictionary {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        DICTIONARIES.iter().position(|d| d.eq_ignore_ascii_case(s)).map(|i| Self(i as u8)).ok_or_else(|| {
            format!("unknown ArUco dictionary `{s}` (OpenCV's names: {})", DICTIONARIES.join(", "))
        })
    }
}

/// A printed board (see the module docs for the spellings and frames).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BoardSpec {
    /// `cols × rows` inner corners, squares `square_m` wide.
    Chessboard { cols: i32, rows: i32, square_m: f64 },
    /// `squares_x × squares_y` squares of side `square_m`, markers `marker_m`.
    Charuco { squares_x: i32, squares_y: i32, square_m: f64, marker_m: f64, dictionary: ArucoDictionary },
    /// `markers_x × markers_y` markers of side `marker_m`, `separation_m` apart, ids from
    /// `first_id`.
    ArucoGrid {
        markers_x: i32,
        markers_y: i32,
        marker_m: f64,
        separation_m: f64,
        dictionary: ArucoDictionary,
        first_id: i32,
    },
}

const SPELLINGS: &str = "chessboard:COLSxROWS:SQUARE_M (inner corners), \
charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares) or \
aruco-grid:COLSxROWS:MARKER_M:SEPARATION_M:DICT[:FIRST_ID] (markers); metres, e.g. chessboard:9x6:0.025";

impl FromStr for BoardSpec {
    type Err = VisionError;

    fn from_str(s: &str) -> Result<Self, VisionError> {
        let bad = |why: &str| VisionError::Invalid(format!("board `{s}`: {why} (expected {SPELLINGS})"));
        let parts: Vec<&str> = s.trim().split(':').collect();
        let grid = |g: &str, what: &str| -> Result<(i32, i32), VisionError> {
            let (c, r) = g.split_once(['x', 'X']).ok_or_else(|| bad("the grid is not COLSxROWS"))?;
            let n = |v: &str| v.trim().parse::<i32>().ok().filter(|n| (2..=1000).contains(n));
            n(c).zip(n(r))
                .ok_or_else(|| bad(&format!("COLS and ROWS must be whole numbers of {what}, at least 2")))
        };
        let length = |v: &str, what: &str| -> Result<f64, VisionError> {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0 && *v < 10.0)
                .ok_or_else(|| bad(&format!("{what} must be a positive length in metres")))
        };
        let dictionary = |v: &str| v.parse::<ArucoDictionary>().map_err(|e| bad(&e));
        let spec = match parts.as_slice() {
            ["chessboard", g, square] => {
                let (cols, rows) = grid(g, "inner corners")?;
                BoardSpec::Chessboard { cols, rows, square_m: length(square, "SQUARE_M")? }
            }
            ["charuco", g, square, marker, dict] => {
                let (squares_x, squares_y) = grid(g, "squares")?;
                let (square_m, marker_m) = (length(square, "SQUARE_M")?, length(marker, "MARKER_M")?);
                if marker_m >= square_m {
                    return Err(bad(
                        "MARKER_M must be smaller than SQUARE_M (the marker sits inside a white square)",
                    ));
                }
                BoardSpec::Charuco { squares_x, squares_y, square_m, marker_m, dictionary: dictionary(dict)? }
            }
            ["aruco-grid", g, marker, separation, dict, rest @ ..] if rest.len() <= 1 => {
                let (markers_x, markers_y) = grid(g, "markers")?;
                let first_id = match rest {
                    [id] => id
                        .trim()
                        .parse::<i32>()
                        .ok()
                        .filter(|i| *i >= 0)
                        .ok_or_else(|| bad("FIRST_ID must be a marker id ≥ 0"))?,
                    _ => 0,
                };
                BoardSpec::ArucoGrid {
                    markers_x,
                    markers_y,
                    marker_m: length(marker, "MARKER_M")?,
                    separation_m: length(separation, "SEPARATION_M")?,
                    dictionary: dictionary(dict)?,
                    first_id,
                }
            }
            [kind @ ("chessboard" | "charuco" | "aruco-grid"), ..] => {
                return Err(bad(&format!("wrong number of fields for a {kind}")))
            }
            _ => return Err(bad("unknown board")),
        };
        let markers = spec.marker_count();
        if let Some((dict, needed)) = markers {
            if needed > dict.size() {
                return Err(bad(&format!(
                    "it needs {needed} markers but {} holds {} (take a larger dictionary)",
                    dict.name(),
                    dict.size()
                )));
            }
        }
        Ok(spec)
    }
}

impl fmt::Display for BoardSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BoardSpec::Chessboard { cols, rows, square_m } => {
                write!(f, "chessboard:{cols}x{rows}:{square_m}")
            }
            BoardSpec::Charuco { squares_x, squares_y, square_m, marker_m, dictionary } => {
                write!(f, "charuco:{squares_x}x{squares_y}:{square_m}:{marker_m}:{}", dictionary.name())
            }
            BoardSpec::ArucoGrid { markers_x, markers_y, marker_m, separation_m, dictionary, first_id } => {
                write!(
                    f,
                    "aruco-grid:{markers_x}x{markers_y}:{marker_m}:{separation_m}:{}:{first_id}",
                    dictionary.name()
                )
            }
        }
    }
}

impl Serialize for BoardSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for BoardSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

impl BoardSpec {
    /// In words, for messages: `9×6 chessboard`, `7×5 ChArUco board (DICT_5X5_100)`,
    /// `5×4 ArUco grid (DICT_6X6_250)`.
    pub fn describe(&self) -> String {
        match self {
            BoardSpec::Chessboard { cols, rows, .. } => format!("{cols}×{rows} chessboard"),
            BoardSpec::Charuco { squares_x, squares_y, dictionary, .. } => {
                format!("{squares_x}×{squares_y} ChArUco board ({})", dictionary.name())
            }
            BoardSpec::ArucoGrid { markers_x, markers_y, dictionary, .. } => {
                format!("{markers_x}×{markers_y} ArUco grid ({})", dictionary.name())
            }
        }
    }

    /// `(dictionary, the highest marker id used + 1)` for marker boards.
    fn marker_count(&self) -> Option<(ArucoDictionary, i32)> {
        match *self {
            BoardSpec::Chessboard { .. } => None,
            // OpenCV puts a marker in every other square.
            BoardSpec::Charuco { squares_x, squares_y, dictionary, .. } => {
                Some((dictionary, squares_x * squares_y / 2))
            }
            BoardSpec::ArucoGrid { markers_x, markers_y, dictionary, first_id, .. } => {
                Some((dictionary, first_id + markers_x * markers_y))
            }
        }
    }

    /// The points a full view of the board gives (chessboard and ChArUco: inner corners;
    /// ArUco grid: 4 per marker).
    pub fn point_count(&self) -> usize {
        match *self {
            BoardSpec::Chessboard { cols, rows, .. } => (cols * rows) as usize,
            BoardSpec::Charuco { squares_x, squares_y, .. } => ((squares_x - 1) * (squares_y - 1)) as usize,
            BoardSpec::ArucoGrid { markers_x, markers_y, .. } => (4 * markers_x * markers_y) as usize,
        }
    }

    /// A chessboard's inner corners in its frame (m), row by row as OpenCV orders them.
    fn chessboard_points(cols: i32, rows: i32, square_m: f64) -> Vec<[f64; 3]> {
        (0..rows)
            .flat_map(|r| (0..cols).map(move |c| [c as f64 * square_m, r as f64 * square_m, 0.0]))
            .collect()
    }
}

/// One view of a board: matching board points (m, board frame) and image points (px).
#[derive(Debug, Clone, PartialEq)]
pub struct BoardView {
    pub object: Vec<[f64; 3]>,
    pub image: Vec<[f64; 2]>,
}

impl BoardView {
    /// The object points as OpenCV wants them (`f32`).
    pub fn object_f32(&self) -> Vector<Point3f> {
        self.object.iter().map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32)).collect()
    }

    /// The image points as OpenCV wants them (`f32`).
    pub fn image_f32(&self) -> Vector<Point2f> {
        self.image.iter().map(|p| Point2f::new(p[0] as f32, p[1] as f32)).collect()
    }
}

/// The OpenCV objects a board is found with.
enum Finder {
    Chessboard { size: Size, object: Vec<[f64; 3]> },
    Charuco { board: Ptr<aruco::CharucoBoard>, dictionary: Ptr<aruco::Dictionary>, corners: Vec<[f64; 3]> },
    ArucoGrid { board: Ptr<aruco::Board>, dictionary: Ptr<aruco::Dictionary> },
}

/// Finds a [`BoardSpec`] in 8-bit grey images.
pub struct BoardDetector {
    spec: BoardSpec,
    finder: Finder,
    /// `cornerSubPix` half-window for chessboards (px); `None`: 11 px or less where the squares
    /// are small (0.4 × the smallest corner spacing, at least 2 px).
    subpix_half_window: Option<i32>,
}

impl BoardDetector {
    pub fn new(spec: BoardSpec) -> Result<Self, VisionError> {
        let finder = match spec {
            BoardSpec::Chessboard { cols, rows, square_m } => Finder::Chessboard {
                size: Size::new(cols, rows),
                object: BoardSpec::chessboard_points(cols, rows, square_m),
            },
            BoardSpec::Charuco { squares_x, squares_y, square_m, marker_m, dictionary } => {
                let dictionary = dictionary.load()?;
                let board = aruco::CharucoBoard::create(
                    squares_x,
                    squares_y,
                    square_m as f32,
                    marker_m as f32,
                    &dictionary,
                )?;
                let corners =
                    board.chessboard_corners().iter().map(|p| [p.x as f64, p.y as f64, p.z as f64]).collect();
                Finder::Charuco { board, dictionary, corners }
            }
            BoardSpec::ArucoGrid { markers_x, markers_y, marker_m, separation_m, dictionary, first_id } => {
                let dictionary = dictionary.load()?;
                let grid = aruco::GridBoard::create(
                    markers_x,
                    markers_y,
                    marker_m as f32,
                    separation_m as f32,
                    &dictionary,
                    first_id,
                )?;
                Finder::ArucoGrid { board: grid.into(), dictionary }
            }
        };
        Ok(Self { spec, finder, subpix_half_window: None })
    }

    /// Fixes the chessboard's `cornerSubPix` half-window (OpenCV's calibration sample: 11 px).
    pub fn with_subpix_half_window(mut self, half: i32) -> Self {
        self.subpix_half_window = Some(half.max(1));
        self
    }

    pub fn spec(&self) -> &BoardSpec {
        &self.spec
    }

    /// The board's points in `grey` (8-bit, one channel), `None` where the board is not found
    /// (chessboard: not wholly in view; ChArUco: fewer than 4 corners interpolated; ArUco grid:
    /// no marker of the board).
    pub fn detect(&self, grey: &Mat) -> Result<Option<BoardView>, VisionError> {
        if grey.empty() {
            return Ok(None);
        }
        if grey.typ() != core::CV_8UC1 {
            return Err(VisionError::Invalid(format!(
                "board detector: expects an 8-bit grey image, got type {}",
                grey.typ()
            )));
        }
        match &self.finder {
            Finder::Chessboard { size, object } => {
                let mut corners = Vector::<Point2f>::new();
                let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
                if !calib3d::find_chessboard_corners(grey, *size, &mut corners, flags)? {
                    return Ok(None);
                }
                let half = self.subpix_half_window.unwrap_or_else(|| {
                    let spacing = smallest_grid_spacing(&corners, size.width as usize);
                    ((0.4 * spacing) as i32).clamp(2, 11)
                });
                let criteria =
                    TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 1e-4)?;
                imgproc::corner_sub_pix(
                    grey,
                    &mut corners,
                    Size::new(half, half),
                    Size::new(-1, -1),
                    criteria,
                )?;
                Ok(Some(BoardView {
                    object: object.clone(),
                    image: corners.iter().map(|p| [p.x as f64, p.y as f64]).collect(),
                }))
            }
            Finder::Charuco { board, dictionary, corners } => {
                // The markers only place the corners roughly. Their corners come from lines fitted
                // to their contours: cornerSubPix on them would pull them onto the chessboard
                // corners a few pixels away (and the chessboard corners with them).
                let Some((marker_corners, marker_ids)) =
                    detect_markers(grey, dictionary, aruco::CORNER_REFINE_CONTOUR)?
                else {
                    return Ok(None);
                };
                let BoardSpec::Charuco { square_m, marker_m, .. } = self.spec else { unreachable!() };
                let view = refine_charuco_corners(
                    grey,
                    board,
                    corners,
                    &marker_corners,
                    &marker_ids,
                    square_m,
                    marker_m,
                )?;
                if view.object.len() < 4 {
                    return Ok(None);
                }
                Ok(Some(view))
            }
            Finder::ArucoGrid { board, dictionary } => {
                let Some((mut marker_corners, marker_ids)) =
                    detect_markers(grey, dictionary, aruco::CORNER_REFINE_CONTOUR)?
                else {
                    return Ok(None);
                };
                refine_marker_corners(grey, &mut marker_corners, dictionary.marker_size() + 2)?;
                let (mut obj, mut img) = (Vector::<Point3f>::new(), Vector::<Point2f>::new());
                aruco::get_board_object_and_image_points(
                    board,
                    &marker_corners,
                    &marker_ids,
                    &mut obj,
                    &mut img,
                )?;
                if obj.len() < 4 {
                    return Ok(None);
                }
                Ok(Some(BoardView {
                    object: obj.iter().map(|p| [p.x as f64, p.y as f64, p.z as f64]).collect(),
                    image: img.iter().map(|p| [p.x as f64, p.y as f64]).collect(),
                }))
            }
        }
    }

    /// The board drawn flat at an exact scale, with a white margin around it, and the map from
    /// board coordinates (m, `z = 0`) to the drawing's pixel centres: `px = H · [x, y, 1]`.
    ///
    /// Every square, marker and margin edge falls on a whole pixel (the scale is chosen so that
    /// every board point is a whole number of pixels from the origin, within 1e-3 px, searched
    /// from 120 to 400 px per unit length; a board with no such scale is refused), so the map is
    /// exact: OpenCV's own `draw` truncates square sizes to whole pixels, which would put the
    /// drawing up to a pixel off any affine map. The layout (which squares carry which marker,
    /// the axes) is read from OpenCV's board object, so it is OpenCV's.
    pub fn draw(&mut self) -> Result<(Mat, Matrix3<f64>), VisionError> {
        let (w_m, h_m) = self.extent_m();
        // Board points (m) that must land on whole pixels, and the unit whose multiples they are.
        let (points, unit): (Vec<[f64; 2]>, f64) = match &self.finder {
            Finder::Chessboard { .. } => {
                let BoardSpec::Chessboard { square_m, .. } = self.spec else { unreachable!() };
                (vec![[0.0, 0.0]], square_m)
            }
            Finder::Charuco { board, .. } => {
                let BoardSpec::Charuco { square_m, .. } = self.spec else { unreachable!() };
                (marker_points(board.obj_points()), square_m)
            }
            Finder::ArucoGrid { board, .. } => {
                let BoardSpec::ArucoGrid { marker_m, .. } = self.spec else { unreachable!() };
                (marker_points(board.obj_points()), marker_m)
            }
        };
        let whole = |v: f64| (v - v.round()).abs() < 1e-3; // the board's points are f32
        let per_unit = (120..=400)
            .find(|&p| {
                let scale = p as f64 / unit;
                points.iter().flatten().chain([w_m, h_m].iter()).all(|v| whole(v * scale))
            })
            .ok_or_else(|| {
                VisionError::Invalid(format!(
                    "board {}: no drawing scale puts every square and marker edge on a whole pixel",
                    self.spec
                ))
            })?;
        let scale = per_unit as f64 / unit; // px per metre
        let margin = per_unit / 2;
        // Where the board's frame origin sits in the drawing, in whole pixels from the corner of
        // the board's outline.
        let origin = match self.spec {
            BoardSpec::Chessboard { .. } => per_unit, // the first inner corner: one square in
            _ => 0,
        };
        let size =
            Size::new((w_m * scale).round() as i32 + 2 * margin, (h_m * scale).round() as i32 + 2 * margin);
        let mut img = Mat::new_size_with_default(size, core::CV_8UC1, Scalar::all(255.0))?;
        let at = |x: f64, y: f64| {
            ((x * scale).round() as i32 + margin + origin, (y * scale).round() as i32 + margin + origin)
        };
        let fill = |img: &mut Mat, x0: i32, y0: i32, w: i32, h: i32| -> Result<(), VisionError> {
            let mut zone = Mat::roi_mut(img, Rect::new(x0, y0, w, h))?;
            zone.set_to(&Scalar::all(0.0), &core::no_array())?;
            Ok(())
        };
        match &self.finder {
            Finder::Chessboard { .. } => {
                let BoardSpec::Chessboard { cols, rows, .. } = self.spec else { unreachable!() };
                for r in 0..=rows {
                    for c in 0..=cols {
                        if (r + c) % 2 == 0 {
                            fill(&mut img, margin + c * per_unit, margin + r * per_unit, per_unit, per_unit)?;
                        }
                    }
                }
            }
            Finder::Charuco { board, dictionary, .. } => {
                let BoardSpec::Charuco { squares_x, squares_y, square_m, .. } = self.spec else {
                    unreachable!()
                };
                let markers = board.obj_points();
                let ids = board.ids();
                // A square without a marker is black.
                let mut carries = vec![false; (squares_x * squares_y) as usize];
                for m in markers.iter() {
                    let c =
                        m.iter().fold((0.0, 0.0), |a, p| (a.0 + p.x as f64 / 4.0, a.1 + p.y as f64 / 4.0));
                    let (col, row) = ((c.0 / square_m).floor() as i32, (c.1 / square_m).floor() as i32);
                    if (0..squares_x).contains(&col) && (0..squares_y).contains(&row) {
                        carries[(row * squares_x + col) as usize] = true;
                    }
                }
                for r in 0..squares_y {
                    for c in 0..squares_x {
                        if !carries[(r * squares_x + c) as usize] {
                            fill(&mut img, margin + c * per_unit, margin + r * per_unit, per_unit, per_unit)?;
                        }
                    }
                }
                draw_markers(&mut img, dictionary, &markers, &ids, &at)?;
            }
            Finder::ArucoGrid { board, dictionary } => {
                draw_markers(&mut img, dictionary, &board.obj_points(), &board.ids(), &at)?;
            }
        }
        let o = (margin + origin) as f64 - 0.5;
        Ok((img, Matrix3::new(scale, 0.0, o, 0.0, scale, o, 0.0, 0.0, 1.0)))
    }

    /// The board's outer size (m): chessboards and ChArUco boards to the outer squares' edges.
    fn extent_m(&self) -> (f64, f64) {
        match self.spec {
            BoardSpec::Chessboard { cols, rows, square_m } => {
                ((cols + 1) as f64 * square_m, (rows + 1) as f64 * square_m)
            }
            BoardSpec::Charuco { squares_x, squares_y, square_m, .. } => {
                (squares_x as f64 * square_m, squares_y as f64 * square_m)
            }
            BoardSpec::ArucoGrid { markers_x, markers_y, marker_m, separation_m, .. } => (
                markers_x as f64 * marker_m + (markers_x - 1) as f64 * separation_m,
                markers_y as f64 * marker_m + (markers_y - 1) as f64 * separation_m,
            ),
        }
    }
}

/// Every marker corner of a board (m).
fn marker_points(markers: Vector<Vector<Point3f>>) -> Vec<[f64; 2]> {
    markers.iter().flat_map(|m| m.iter().map(|p| [p.x as f64, p.y as f64]).collect::<Vec<_>>()).collect()
}

/// Draws each marker (id `ids[i]`, OpenCV's image of it with a 1-cell border) axis-aligned at its
/// board corners, `at` mapping board metres to whole drawing pixels. The marker's first corner
/// is its image's top-left, as OpenCV's `drawPlanarBoard` places it.
fn draw_markers(
    img: &mut Mat,
    dictionary: &Ptr<aruco::Dictionary>,
    markers: &Vector<Vector<Point3f>>,
    ids: &Vector<i32>,
    at: &dyn Fn(f64, f64) -> (i32, i32),
) -> Result<(), VisionError> {
    for (m, id) in markers.iter().zip(ids.iter()) {
        let c: Vec<(i32, i32)> = m.iter().map(|p| at(p.x as f64, p.y as f64)).collect();
        let (x0, y0) = c[0];
        let side = c[1].0 - x0;
        if side <= 0 || c[2] != (c[1].0, c[1].1 + side) || c[1].1 != y0 || c[3] != (x0, y0 + side) {
            return Err(VisionError::Invalid(format!(
                "board drawing: marker {id}'s corners {c:?} are not an axis-aligned square from the top-left"
            )));
        }
        let mut tile = Mat::default();
        aruco::draw_marker(dictionary, id, side, &mut tile, 1)?;
        let mut zone = Mat::roi_mut(img, Rect::new(x0, y0, side, side))?;
        tile.copy_to(&mut zone)?;
    }
    Ok(())
}

/// A ChArUco board's inner corners from its detected markers.
///
/// Per corner: the homography from the board to the image through the corners of the (up to
/// two) markers that touch it (their corners from their contours' lines) gives its approximate place; `cornerSubPix` then refines it with a
/// half-window just inside the white margin between the corner and those markers
/// (`(SQUARE_M − MARKER_M)/2` at the local scale, less 1 px, 2–10 px), so the markers' own edges
/// never enter the window. OpenCV 4.6's `interpolateCornersCharuco` sizes its window by the
/// diagonal distance to the marker corners instead, which lets the marker edges in and put
/// corners up to 7 px off on a 30/22 mm board at 25 px per square (measured on the synthetic
/// board camera). A corner that moves more than its window is dropped; so is a set of corners
/// on one line.
fn refine_charuco_corners(
    grey: &Mat,
    board: &Ptr<aruco::CharucoBoard>,
    corners: &[[f64; 3]],
    marker_corners: &Vector<Vector<Point2f>>,
    marker_ids: &Vector<i32>,
    square_m: f64,
    marker_m: f64,
) -> Result<BoardView, VisionError> {
    let detected: std::collections::HashMap<i32, Vector<Point2f>> =
        marker_ids.iter().zip(marker_corners.iter()).collect();
    let (board_ids, board_markers, nearest) = (board.ids(), board.obj_points(), board.nearest_marker_idx());
    let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 40, 1e-3)?;
    let margin_m = (square_m - marker_m) / 2.0;
    let mut view = BoardView { object: Vec::new(), image: Vec::new() };
    let mut ids = Vector::<i32>::new();
    for (cid, obj) in corners.iter().enumerate() {
        let (mut src, mut dst) = (Vector::<core::Point2d>::new(), Vector::<core::Point2d>::new());
        for mi in nearest.get(cid)?.iter() {
            let (Ok(id), Ok(m)) = (board_ids.get(mi as usize), board_markers.get(mi as usize)) else {
                continue;
            };
            if let Some(img) = detected.get(&id) {
                for (o, p) in m.iter().zip(img.iter()) {
                    src.push(core::Point2d::new(o.x as f64, o.y as f64));
                    dst.push(core::Point2d::new(p.x as f64, p.y as f64));
                }
            }
        }
        if src.len() < 4 {
            continue;
        }
        let h = calib3d::find_homography(&src, &dst, &mut core::no_array(), 0, 3.0)?;
        if h.empty() {
            continue;
        }
        let hm = Matrix3::from_fn(|r, c| *h.at_2d::<f64>(r as i32, c as i32).unwrap_or(&f64::NAN));
        let map = |x: f64, y: f64| {
            let q = hm * nalgebra::Vector3::new(x, y, 1.0);
            nalgebra::Vector2::new(q.x / q.z, q.y / q.z)
        };
        let at = map(obj[0], obj[1]);
        if !at.x.is_finite() || !at.y.is_finite() {
            continue;
        }
        let margin_px =
            (map(obj[0] + margin_m, obj[1]) - at).norm().min((map(obj[0], obj[1] + margin_m) - at).norm());
        let half = ((margin_px - 1.0).floor() as i32).clamp(2, 10);
        let (w, hgt) = (grey.cols() as f64, grey.rows() as f64);
        if at.x < half as f64 + 1.0
            || at.y < half as f64 + 1.0
            || at.x > w - half as f64 - 2.0
            || at.y > hgt - half as f64 - 2.0
        {
            continue;
        }
        let mut p = Vector::<Point2f>::from_iter([Point2f::new(at.x as f32, at.y as f32)]);
        imgproc::corner_sub_pix(grey, &mut p, Size::new(half, half), Size::new(-1, -1), criteria)?;
        let q = p.get(0)?;
        let moved = ((q.x as f64 - at.x).powi(2) + (q.y as f64 - at.y).powi(2)).sqrt();
        if moved > half as f64 {
            continue;
        }
        view.object.push(*obj);
        view.image.push([q.x as f64, q.y as f64]);
        ids.push(cid as i32);
    }
    if view.object.len() >= 4 && aruco::test_charuco_corners_collinear(board, &ids)? {
        view.object.clear();
        view.image.clear();
    }
    Ok(view)
}

/// Refines each marker's 4 outer corners with `cornerSubPix`, its half-window kept inside the
/// marker's black border (one cell: the marker's side / `cells`, less 1 px, 1–5 px) so that the
/// marker's own bits never enter it (OpenCV's default 5 px window reaches them on markers under
/// about 50 px). A corner that moves more than its window keeps its contour estimate.
fn refine_marker_corners(
    grey: &Mat,
    markers: &mut Vector<Vector<Point2f>>,
    cells: i32,
) -> Result<(), VisionError> {
    let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 40, 1e-3)?;
    let (w, h) = (grey.cols() as f32, grey.rows() as f32);
    for i in 0..markers.len() {
        let mut m = markers.get(i)?;
        let side = (0..4)
            .map(|k| {
                let (a, b) = (m.get(k).unwrap_or_default(), m.get((k + 1) % 4).unwrap_or_default());
                ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt()
            })
            .fold(f32::INFINITY, f32::min);
        let half = ((side / cells as f32 - 1.0).floor() as i32).clamp(1, 5);
        let before = m.clone();
        let inside = before.iter().all(|p| {
            p.x > half as f32 + 1.0
                && p.y > half as f32 + 1.0
                && p.x < w - half as f32 - 2.0
                && p.y < h - half as f32 - 2.0
        });
        if !inside {
            continue;
        }
        imgproc::corner_sub_pix(grey, &mut m, Size::new(half, half), Size::new(-1, -1), criteria)?;
        let mut kept = Vector::<Point2f>::new();
        for (a, b) in before.iter().zip(m.iter()) {
            let moved = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
            kept.push(if moved > half as f32 { a } else { b });
        }
        markers.set(i, kept)?;
    }
    Ok(())
}

/// ArUco markers in `grey` (corners refined by `refinement`, an `aruco::CORNER_REFINE_*`); `None`
/// without any.
#[allow(clippy::type_complexity)]
fn detect_markers(
    grey: &Mat,
    dictionary: &Ptr<aruco::Dictionary>,
    refinement: i32,
) -> Result<Option<(Vector<Vector<Point2f>>, Vector<i32>)>, VisionError> {
    let (mut corners, mut ids, mut rejected) =
        (Vector::<Vector<Point2f>>::new(), Vector::<i32>::new(), Vector::<Vector<Point2f>>::new());
    let mut params = aruco::DetectorParameters::create()?;
    params.set_corner_refinement_method(refinement);
    aruco::detect_markers(grey, dictionary, &mut corners, &mut ids, &params, &mut rejected)?;
    Ok((!ids.is_empty()).then_some((corners, ids)))
}

/// The smallest distance between neighbouring corners of a chessboard's grid (px).
fn smallest_grid_spacing(corners: &Vector<Point2f>, cols: usize) -> f64 {
    let p: Vec<Point2f> = corners.to_vec();
    let mut best = f64::INFINITY;
    for (i, a) in p.iter().enumerate() {
        for j in [i + 1, i + cols] {
            if (j == i + 1 && (i + 1) % cols == 0) || j >= p.len() {
                continue;
            }
            let b = p[j];
            best = best.min((((a.x - b.x).powi(2) + (a.y - b.y).powi(2)) as f64).sqrt());
        }
    }
    if best.is_finite() {
        best
    } else {
        27.5
    }
}

/// Tuning of [`BoardEstimator`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BoardEstimatorParams {
    /// Fewest board points for a pose (ChArUco and ArUco boards may be partly hidden).
    pub min_points: usize,
    /// Floor of the corner noise behind the covariance, px (added in quadrature to the measured
    /// residual noise).
    pub min_sigma_px: f64,
    /// Largest RMS reprojection error of an accepted pose, px.
    pub max_rms_px: f64,
    /// A chessboard's `cornerSubPix` half-window, px (OpenCV's calibration sample: 11); unset:
    /// 0.4 × the smallest corner spacing, 2–11 px, so that the window never reaches the next
    /// corner.
    pub subpix_half_window_px: Option<i32>,
}

impl Default for BoardEstimatorParams {
    fn default() -> Self {
        Self { min_points: 6, min_sigma_px: 0.01, max_rms_px: 2.0, subpix_half_window_px: None }
    }
}

/// The pose stage for a printed board: the board's pose with covariance in the camera frame.
///
/// Per frame: the board's points ([`BoardDetector`]) → SQPnP → Levenberg–Marquardt on the
/// reprojection error → covariance `σ² (JᵀJ)⁻¹` of `(rvec, tvec)`, with `J` the reprojection
/// Jacobian (2n×6) and `σ² = Σ r² / (2n − 6) + min_sigma_px²` the corners' noise **measured from
/// this frame's residuals** (i.i.d. corners: cornerSubPix refines each corner on its own), then
/// converted to the ROS convention ([`ros_covariance_from_rvec_tvec`]). The empirical N-frame
/// covariance is the service's `covariance = "window"` on top of this, as for every pose stage.
pub struct BoardEstimator {
    detector: BoardDetector,
    params: BoardEstimatorParams,
}

impl BoardEstimator {
    pub fn new(spec: BoardSpec, params: BoardEstimatorParams) -> Result<Self, VisionError> {
        let mut detector = BoardDetector::new(spec)?;
        if let Some(half) = params.subpix_half_window_px {
            detector = detector.with_subpix_half_window(half);
        }
        Ok(Self { detector, params })
    }

    pub fn detector(&self) -> &BoardDetector {
        &self.detector
    }

    /// The board's pose from `view`'s points, seen through `k` (3×3, px) with distortion
    /// `dist` (OpenCV's coefficients; empty or zeros for an undistorted frame).
    pub fn estimate_from_view(
        &self,
        view: &BoardView,
        k: &Matrix3<f64>,
        dist: &[f64],
    ) -> Result<CameraEstimate, VisionError> {
        let n = view.object.len();
        if n < self.params.min_points.max(4) {
            return Err(VisionError::NoEstimate(format!(
                "board {}: {n} points found, fewer than {}",
                self.detector.spec,
                self.params.min_points.max(4)
            )));
        }
        let kmat = Mat::from_slice_2d(&[
            [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
            [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
            [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
        ])?;
        let dist = if dist.is_empty() {
            Mat::zeros(1, 5, core::CV_64F)?.to_mat()?
        } else {
            Mat::from_slice(dist)?.try_clone()?
        };
        let pose = solve_pose(&view.object, &view.image, &kmat, &dist, PnpSolver::SqPnp)?;
        let (rms_px, residual_sigma_px, j) =
            reprojection_statistics(&view.object, &view.image, &pose, &kmat, &dist)?;
        if rms_px > self.params.max_rms_px {
            return Err(VisionError::NoEstimate(format!(
                "board {}: reprojection error {rms_px:.2} px exceeds {:.2} px",
                self.detector.spec, self.params.max_rms_px
            )));
        }
        let sigma_px = (residual_sigma_px.powi(2) + self.params.min_sigma_px.powi(2)).sqrt();
        let jtj: DMatrix<f64> = j.transpose() * &j;
        let a = jtj
            .try_inverse()
            .ok_or_else(|| VisionError::NoEstimate("degenerate board pose: JᵀJ is singular".into()))?;
        let cov_rt = Matrix6::from_fn(|r, c| a[(r, c)] * sigma_px * sigma_px);
        let covariance = ros_covariance_from_rvec_tvec(&pose, &cov_rt);
        Ok(CameraEstimate { pose, covariance, rms_px, sigma_px, corners: view.image.clone() })
    }
}

impl PoseEstimator for BoardEstimator {
    fn estimate(
        &mut self,
        grey: &Mat,
        k: &Matrix3<f64>,
        roi: Option<Rect>,
    ) -> Result<CameraEstimate, VisionError> {
        let (region, offset) = match roi {
            Some(r) => {
                let full = Rect::new(0, 0, grey.cols(), grey.rows());
                let (mx, my) = (r.width / 4 + 8, r.height / 4 + 8);
                let grown = Rect::new(r.x - mx, r.y - my, r.width + 2 * mx, r.height + 2 * my) & full;
                if grown.width < 16 || grown.height < 16 {
                    return Err(VisionError::NoEstimate("detection box outside the frame".into()));
                }
                (Mat::roi(grey, grown)?.try_clone()?, [grown.x as f64, grown.y as f64])
            }
            None => (grey.clone(), [0.0, 0.0]),
        };
        let mut view = self
            .detector
            .detect(&region)?
            .ok_or_else(|| VisionError::NoEstimate(format!("no {} found", self.detector.spec.describe())))?;
        for p in &mut view.image {
            p[0] += offset[0];
            p[1] += offset[1];
        }
        self.estimate_from_view(&view, k, &[])
    }
}

/// A synthetic camera that views a printed board: the board's flat drawing warped through
/// `K · camera_from_board` (exact planar projection, bilinear) onto a grey background, blurred
/// (Gaussian, `blur_sigma_px`; 0 = none) and with i.i.d. Gaussian sensor noise (`noise_grey`
/// grey levels, seeded). `k` is 3×3 (px), `size` `(width, height)` px; no lens distortion.
pub fn render_board_view(
    detector: &mut BoardDetector,
    k: &Matrix3<f64>,
    camera_from_board: &Isometry3<f64>,
    size: (i32, i32),
    blur_sigma_px: f64,
    noise_grey: f64,
    seed: u64,
) -> Result<Mat, VisionError> {
    let (drawing, board_to_px) = detector.draw()?;
    // board (x, y, 1) → image: K [r1 r2 t].
    let m = camera_from_board.to_homogeneous();
    let rt = Matrix3::from_columns(&[
        m.fixed_view::<3, 1>(0, 0).into_owned(),
        m.fixed_view::<3, 1>(0, 1).into_owned(),
        m.fixed_view::<3, 1>(0, 3).into_owned(),
    ]);
    let drawing_to_image = k
        * rt
        * board_to_px
            .try_inverse()
            .ok_or_else(|| VisionError::Invalid("board drawing: singular map".into()))?;
    let h = Mat::from_slice_2d(&[
        [drawing_to_image[(0, 0)], drawing_to_image[(0, 1)], drawing_to_image[(0, 2)]],
        [drawing_to_image[(1, 0)], drawing_to_image[(1, 1)], drawing_to_image[(1, 2)]],
        [drawing_to_image[(2, 0)], drawing_to_image[(2, 1)], drawing_to_image[(2, 2)]],
    ])?;
    // Pre-blur the drawing by the downscale so that bilinear sampling does not alias.
    let scale = (drawing_to_image.fixed_view::<2, 2>(0, 0).determinant().abs()).sqrt();
    let mut src = drawing;
    if scale < 0.5 {
        let mut smooth = Mat::default();
        let s = 0.5 / scale;
        imgproc::gaussian_blur(&src, &mut smooth, Size::new(0, 0), s, s, core::BORDER_REPLICATE)?;
        src = smooth;
    }
    let mut img = Mat::default();
    imgproc::warp_perspective(
        &src,
        &mut img,
        &h,
        Size::new(size.0, size.1),
        imgproc::INTER_LINEAR,
        core::BORDER_CONSTANT,
        Scalar::all(90.0),
    )?;
    if blur_sigma_px > 0.0 {
        let mut b = Mat::default();
        imgproc::gaussian_blur(
            &img,
            &mut b,
            Size::new(0, 0),
            blur_sigma_px,
            blur_sigma_px,
            core::BORDER_REPLICATE,
        )?;
        img = b;
    }
    if noise_grey > 0.0 {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let normal = Normal::new(0.0, noise_grey).map_err(|e| VisionError::Invalid(format!("noise: {e}")))?;
        let data = img.data_bytes_mut()?;
        for v in data.iter_mut() {
            *v = (*v as f64 + normal.sample(&mut rng)).round().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_specs_parse_print_and_name_their_problem() {
        for s in [
            "chessboard:9x6:0.025",
            "charuco:5x7:0.04:0.03:DICT_5X5_100",
            "aruco-grid:4x5:0.04:0.01:DICT_6X6_250:0",
        ] {
            let b: BoardSpec = s.parse().unwrap();
            assert_eq!(b.to_string(), s);
        }
        let b: BoardSpec = "aruco-grid:4x5:0.04:0.01:dict_6x6_250".parse().unwrap();
        assert_eq!(b.point_count(), 80);
        let err = |s: &str| s.parse::<BoardSpec>().unwrap_err().to_string();
        assert!(err("chessboard:9-6:0.025").contains("COLSxROWS"));
        assert!(err("chessboard:1x6:0.025").contains("at least 2"));
        assert!(err("chessboard:9x6:-1").contains("SQUARE_M"));
        assert!(err("charuco:5x7:0.04:0.05:DICT_5X5_100").contains("smaller than SQUARE_M"));
        assert!(err("charuco:5x7:0.04:0.03:DICT_9X9_1").contains("unknown ArUco dictionary"));
        assert!(err("charuco:20x20:0.04:0.03:DICT_4X4_50").contains("needs 200 markers"));
        assert!(err("charuco:5x7:0.04").contains("wrong number of fields"));
        assert!(err("aruco-grid:4x5:0.04:0.01:DICT_6X6_250:-3").contains("FIRST_ID"));
        assert!(err("circles:4x11:0.02").contains("unknown board"));
    }
}
