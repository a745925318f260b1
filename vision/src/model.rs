//! Known target objects: a polygon mesh to render and the model features the markerless
//! estimator matches.
//!
//! Model frame (all lengths in metres): origin at the centre of the plate's top face, `x` along
//! the plate's long side, `y` along its short side, `z` out of the top face. The target pose the
//! vision host reports is the pose of this frame.

use std::path::Path;

use nalgebra::Vector3;

use crate::VisionError;

/// One planar polygon face. Vertices are indices into [`Mesh::vertices`], counter-clockwise seen
/// from outside (the face normal points out of the object).
#[derive(Debug, Clone, PartialEq)]
pub struct Face {
    pub vertices: Vec<usize>,
    /// Diffuse reflectance per channel, BGR in `[0, 1]`.
    pub albedo: [f64; 3],
}

/// A polygon mesh in the model frame (m).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    pub vertices: Vec<Vector3<f64>>,
    pub faces: Vec<Face>,
}

impl Mesh {
    /// Adds an axis-aligned box `[min, max]` (m) with outward faces of one albedo.
    pub fn add_box(&mut self, min: [f64; 3], max: [f64; 3], albedo: [f64; 3]) {
        let b = self.vertices.len();
        for k in 0..8 {
            let x = if k & 1 == 0 { min[0] } else { max[0] };
            let y = if k & 2 == 0 { min[1] } else { max[1] };
            let z = if k & 4 == 0 { min[2] } else { max[2] };
            self.vertices.push(Vector3::new(x, y, z));
        }
        // Corner index k = x | y << 1 | z << 2.
        let quads = [
            [4, 5, 7, 6], // top (+z)
            [0, 2, 3, 1], // bottom (−z)
            [0, 1, 5, 4], // −y
            [2, 6, 7, 3], // +y
            [0, 4, 6, 2], // −x
            [1, 3, 7, 5], // +x
        ];
        for q in quads {
            self.faces.push(Face { vertices: q.iter().map(|i| b + i).collect(), albedo });
        }
    }

    /// Checks that every face has at least 3 valid vertex indices and every number is finite.
    pub fn validate(&self) -> Result<(), VisionError> {
        if self.vertices.is_empty() || self.faces.is_empty() {
            return Err(VisionError::Invalid("mesh: no vertices or no faces".into()));
        }
        if self.vertices.iter().any(|v| !v.iter().all(|x| x.is_finite())) {
            return Err(VisionError::Invalid("mesh: non-finite vertex coordinate".into()));
        }
        for (i, f) in self.faces.iter().enumerate() {
            if f.vertices.len() < 3 {
                return Err(VisionError::Invalid(format!(
                    "mesh: face {i} has {} vertices",
                    f.vertices.len()
                )));
            }
            if let Some(&bad) = f.vertices.iter().find(|&&v| v >= self.vertices.len()) {
                return Err(VisionError::Invalid(format!(
                    "mesh: face {i} uses vertex {bad}, the mesh has {}",
                    self.vertices.len()
                )));
            }
        }
        Ok(())
    }

    /// Loads a Wavefront OBJ (`v`/`f` records; `f` may use `i/t/n` and negative indices) or an
    /// ASCII PLY (`vertex` x, y, z and `face` vertex-index lists), scaled by `scale` (e.g. 0.001
    /// for a file in millimetres). Every face gets `albedo`.
    pub fn load(path: &Path, scale: f64, albedo: [f64; 3]) -> Result<Mesh, VisionError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| VisionError::Invalid(format!("mesh {}: {e}", path.display())))?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let mesh = match ext.as_str() {
            "obj" => parse_obj(&text, scale, albedo),
            "ply" => parse_ply(&text, scale, albedo),
            other => Err(format!("unknown mesh format '.{other}' (OBJ or ASCII PLY)")),
        }
        .map_err(|e| VisionError::Invalid(format!("mesh {}: {e}", path.display())))?;
        mesh.validate().map_err(|e| VisionError::Invalid(format!("mesh {}: {e}", path.display())))?;
        Ok(mesh)
    }
}

fn parse_f64(s: &str, line: usize) -> Result<f64, String> {
    s.parse::<f64>().map_err(|_| format!("line {line}: '{s}' is not a number"))
}

fn parse_obj(text: &str, scale: f64, albedo: [f64; 3]) -> Result<Mesh, String> {
    let mut mesh = Mesh::default();
    for (n, line) in text.lines().enumerate() {
        let n = n + 1;
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it.take(3).map(|s| parse_f64(s, n)).collect::<Result<_, _>>()?;
                if c.len() != 3 {
                    return Err(format!("line {n}: a vertex needs 3 coordinates"));
                }
                mesh.vertices.push(Vector3::new(c[0], c[1], c[2]) * scale);
            }
            Some("f") => {
                let mut face = Vec::new();
                for tok in it {
                    let idx = tok.split('/').next().unwrap_or("");
                    let i: i64 = idx.parse().map_err(|_| format!("line {n}: bad face index '{tok}'"))?;
                    let nv = mesh.vertices.len() as i64;
                    let i = if i < 0 { nv + i } else { i - 1 };
                    if i < 0 || i >= nv {
                        return Err(format!("line {n}: face index {tok} outside the {nv} vertices so far"));
                    }
                    face.push(i as usize);
                }
                mesh.faces.push(Face { vertices: face, albedo });
            }
            _ => {}
        }
    }
    Ok(mesh)
}

fn parse_ply(text: &str, scale: f64, albedo: [f64; 3]) -> Result<Mesh, String> {
    let mut lines = text.lines().enumerate();
    if lines.next().map(|(_, l)| l.trim()) != Some("ply") {
        return Err("not a PLY file (first line is not 'ply')".into());
    }
    let (mut n_vertex, mut n_face) = (0usize, 0usize);
    let mut vertex_props: Vec<String> = Vec::new();
    let mut current = String::new();
    for (n, line) in lines.by_ref() {
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.as_slice() {
            ["format", fmt, ..] if *fmt != "ascii" => {
                return Err(format!("line {}: PLY format '{fmt}' is not supported (ASCII only)", n + 1))
            }
            ["element", name, count] => {
                current = name.to_string();
                let c = count.parse().map_err(|_| format!("line {}: bad element count", n + 1))?;
                match *name {
                    "vertex" => n_vertex = c,
                    "face" => n_face = c,
                    _ => {}
                }
            }
            ["property", .., name] if current == "vertex" => vertex_props.push(name.to_string()),
            ["end_header"] => break,
            _ => {}
        }
    }
    let pos = |name: &str| vertex_props.iter().position(|p| p == name);
    let (Some(ix), Some(iy), Some(iz)) = (pos("x"), pos("y"), pos("z")) else {
        return Err("PLY vertices need x, y and z properties".into());
    };
    let mut mesh = Mesh::default();
    for _ in 0..n_vertex {
        let (n, line) = lines.next().ok_or("PLY ends inside the vertex list")?;
        let v: Vec<f64> = line.split_whitespace().map(|s| parse_f64(s, n + 1)).collect::<Result<_, _>>()?;
        if v.len() < vertex_props.len() {
            return Err(format!(
                "line {}: {} values for {} vertex properties",
                n + 1,
                v.len(),
                vertex_props.len()
            ));
        }
        mesh.vertices.push(Vector3::new(v[ix], v[iy], v[iz]) * scale);
    }
    for _ in 0..n_face {
        let (n, line) = lines.next().ok_or("PLY ends inside the face list")?;
        let v: Vec<usize> = line
            .split_whitespace()
            .map(|s| s.parse::<usize>().map_err(|_| format!("line {}: bad face index '{s}'", n + 1)))
            .collect::<Result<_, _>>()?;
        let Some((&count, idx)) = v.split_first() else { continue };
        if idx.len() != count {
            return Err(format!("line {}: face says {count} vertices, lists {}", n + 1, idx.len()));
        }
        mesh.faces.push(Face { vertices: idx.to_vec(), albedo });
    }
    Ok(mesh)
}

/// The features the markerless estimator matches: two planar quadrilaterals of the model, each
/// with its corners counter-clockwise seen from `+z` (m, model frame). The outer one must be the
/// brightest large region of the object, the inner one a darker region inside it, placed so that
/// the pair has no symmetry (that fixes the corner correspondence).
#[derive(Debug, Clone, PartialEq)]
pub struct QuadFeatures {
    pub outer: [Vector3<f64>; 4],
    pub inner: [Vector3<f64>; 4],
}

impl QuadFeatures {
    /// The 8 model points in the order the estimator reports image corners: outer then inner.
    pub fn points(&self) -> Vec<[f64; 3]> {
        self.outer.iter().chain(&self.inner).map(|p| [p.x, p.y, p.z]).collect()
    }
}

/// A target object: what the synthetic camera renders and what the estimator looks for.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetModel {
    pub name: String,
    pub mesh: Mesh,
    /// `None` for a mesh without estimator features (it can be rendered, not estimated).
    pub features: Option<QuadFeatures>,
    /// The mesh is built bottom-up from convex parts stacked along `+z` and is seen from its
    /// `+z` side: the renderer paints visible faces in mesh order. Otherwise (loaded meshes) it
    /// paints them far to near by centroid depth.
    pub layered: bool,
}

/// Plate size `(x, y, thickness)` of [`TargetModel::pi_board_on_plate`], m.
pub const PLATE_SIZE: [f64; 3] = [0.160, 0.110, 0.005];
/// Board (Raspberry-Pi-like, 85 × 56 × 1.6 mm) size, m.
pub const BOARD_SIZE: [f64; 3] = [0.085, 0.056, 0.0016];
/// Centre of the board on the plate, m (off-centre so that the features have no symmetry).
pub const BOARD_CENTRE: [f64; 2] = [0.025, 0.010];

impl TargetModel {
    /// A Raspberry-Pi-like board on a light aluminium plate: the plate (160 × 110 × 5 mm), the
    /// green board (85 × 56 × 1.6 mm) off-centre on it, and components on the board (a dark SoC,
    /// a USB/Ethernet block, a header strip) kept inside the board's outline.
    pub fn pi_board_on_plate() -> Self {
        let mut mesh = Mesh::default();
        let [px, py, pt] = PLATE_SIZE;
        let aluminium = [0.82, 0.83, 0.85];
        mesh.add_box([-px / 2.0, -py / 2.0, -pt], [px / 2.0, py / 2.0, 0.0], aluminium);
        // The plate's sides are bead-blasted and in the plate's own shadow: darker than its top.
        for f in mesh.faces.iter_mut().skip(2) {
            f.albedo = [0.18, 0.18, 0.19];
        }
        let [bx, by, bt] = BOARD_SIZE;
        let [cx, cy] = BOARD_CENTRE;
        let pcb = [0.20, 0.42, 0.16];
        mesh.add_box([cx - bx / 2.0, cy - by / 2.0, 0.0], [cx + bx / 2.0, cy + by / 2.0, bt], pcb);
        // Bare FR4 at the board's cut edges is pale: the edge of the dark top stays visible.
        for f in mesh.faces.iter_mut().skip(8) {
            f.albedo = [0.62, 0.74, 0.78];
        }
        // Components, inset ≥ 9 mm from the board edges.
        mesh.add_box([cx - 0.012, cy - 0.008, bt], [cx + 0.002, cy + 0.006, bt + 0.0012], [0.08, 0.08, 0.08]);
        mesh.add_box([cx + 0.010, cy - 0.015, bt], [cx + 0.030, cy + 0.002, bt + 0.006], [0.45, 0.45, 0.47]);
        mesh.add_box([cx - 0.030, cy + 0.012, bt], [cx + 0.020, cy + 0.017, bt + 0.003], [0.10, 0.10, 0.10]);
        let q = |x0: f64, y0: f64, x1: f64, y1: f64, z: f64| {
            [
                Vector3::new(x0, y0, z),
                Vector3::new(x1, y0, z),
                Vector3::new(x1, y1, z),
                Vector3::new(x0, y1, z),
            ]
        };
        let features = QuadFeatures {
            outer: q(-px / 2.0, -py / 2.0, px / 2.0, py / 2.0, 0.0),
            inner: q(cx - bx / 2.0, cy - by / 2.0, cx + bx / 2.0, cy + by / 2.0, bt),
        };
        Self { name: "pi_board".into(), mesh, features: Some(features), layered: true }
    }

    /// A built-in model by name (`pi_board`).
    pub fn builtin(name: &str) -> Result<Self, VisionError> {
        match name {
            "pi_board" => Ok(Self::pi_board_on_plate()),
            other => Err(VisionError::Invalid(format!("unknown built-in model '{other}' (known: pi_board)"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obj_and_ply_load_the_same_square() {
        let dir = tempfile::tempdir().unwrap();
        let obj = dir.path().join("sq.obj");
        std::fs::write(&obj, "# square\nv 0 0 0\nv 10 0 0\nv 10 10 0\nv 0 10 0\nf 1/1/1 2/2/2 3 -1\n")
            .unwrap();
        let ply = dir.path().join("sq.ply");
        std::fs::write(
            &ply,
            "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n10 10 0\n0 10 0\n4 0 1 2 3\n",
        )
        .unwrap();
        let a = Mesh::load(&obj, 0.001, [0.5; 3]).unwrap();
        let b = Mesh::load(&ply, 0.001, [0.5; 3]).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.faces[0].vertices, vec![0, 1, 2, 3]);
        assert!((a.vertices[2] - Vector3::new(0.01, 0.01, 0.0)).norm() < 1e-15);
    }

    #[test]
    fn bad_meshes_are_refused_with_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.obj");
        std::fs::write(&p, "v 0 0 0\nv 1 0 0\nf 1 2 7\n").unwrap();
        let e = Mesh::load(&p, 1.0, [0.5; 3]).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("outside"), "{e}");
        let p = dir.path().join("bin.ply");
        std::fs::write(&p, "ply\nformat binary_little_endian 1.0\nend_header\n").unwrap();
        assert!(Mesh::load(&p, 1.0, [0.5; 3]).unwrap_err().to_string().contains("ASCII only"));
        let p = dir.path().join("x.stl");
        std::fs::write(&p, "solid").unwrap();
        assert!(Mesh::load(&p, 1.0, [0.5; 3]).unwrap_err().to_string().contains("unknown mesh format"));
    }

    #[test]
    fn the_builtin_model_is_valid_and_its_features_are_asymmetric() {
        let m = TargetModel::pi_board_on_plate();
        m.mesh.validate().unwrap();
        let f = m.features.unwrap();
        let centre = |q: &[Vector3<f64>; 4]| q.iter().sum::<Vector3<f64>>() / 4.0;
        let off = centre(&f.inner) - centre(&f.outer);
        // Off-centre in both x and y: no rotation by 180° maps the pair onto itself.
        assert!(off.x.abs() > 0.01 && off.y.abs() > 0.005);
    }
}
