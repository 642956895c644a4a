//! Pictures of voxel grids: an oblique perspective rendering of the occupied voxels as shaded
//! cubes (z-buffered, outlined, outside-FOV voxels darker, the camera frustum drawn), and a PLY
//! point cloud of the voxel centres for MeshLab / CloudCompare.

use super::{bail, Result, ViewError};

/// A labelled voxel grid placed in a right-handed world frame.
pub struct VoxelScene<'a> {
    /// Class id per voxel, row-major over `dims`; 0 = empty, 255 = unknown (not drawn).
    pub labels: &'a [u8],
    /// Grid size.
    pub dims: [usize; 3],
    /// Which world axis (0 = x, 1 = y, 2 = z) each grid axis runs along.
    pub axes: [usize; 3],
    /// World position of the corner of voxel (0, 0, 0).
    pub origin: [f64; 3],
    /// Edge length of a voxel (metres).
    pub voxel_size: f64,
    /// The world's up direction.
    pub up: [f64; 3],
    /// RGB colour per class id.
    pub colors: &'a [[u8; 3]],
    /// Optional per-voxel field-of-view mask (same order as `labels`); voxels outside are darker.
    pub fov: Option<&'a [bool]>,
    /// Optional camera to draw: centre and the four image corners at the far plane (world).
    pub frustum: Option<Frustum>,
    /// Classes left out of the picture (e.g. NYUv2's ceiling, which would hide the room).
    pub hidden: &'a [u8],
}

/// A camera frustum in world coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Frustum {
    /// Optical centre.
    pub center: [f64; 3],
    /// Image corners at the far plane: top-left, top-right, bottom-right, bottom-left.
    pub corners: [[f64; 3]; 4],
}

impl Frustum {
    /// The frustum of a pinhole camera `(fx, fy, cx, cy)` with image size `(w, h)`, camera-to-world
    /// pose `pose` (row-major 4x4, OpenCV axes: x right, y down, z forward), cut at depth `far`.
    pub fn pinhole(k: [f64; 4], size: (u32, u32), pose: &[[f64; 4]; 4], far: f64) -> Self {
        let [fx, fy, cx, cy] = k;
        let (w, h) = (size.0 as f64, size.1 as f64);
        let to_world = |p: [f64; 3]| -> [f64; 3] {
            let mut o = [0.0; 3];
            for (r, v) in o.iter_mut().enumerate() {
                *v = pose[r][0] * p[0] + pose[r][1] * p[1] + pose[r][2] * p[2] + pose[r][3];
            }
            o
        };
        let corner = |u: f64, v: f64| to_world([(u - cx) / fx * far, (v - cy) / fy * far, far]);
        Self {
            center: to_world([0.0; 3]),
            corners: [
                corner(0.0, 0.0),
                corner(w, 0.0),
                corner(w, h),
                corner(0.0, h),
            ],
        }
    }
}

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: V3) -> V3 {
    let l = dot(a, a).sqrt();
    if l > 0.0 {
        scale(a, 1.0 / l)
    } else {
        a
    }
}

/// A perspective view: eye, orthonormal basis, focal length in pixels, image size.
struct View {
    eye: V3,
    right: V3,
    down: V3,
    fwd: V3,
    f: f64,
    w: usize,
    h: usize,
}

impl View {
    /// Pixel (x, y) and depth of a world point, or `None` behind the eye.
    fn project(&self, p: V3) -> Option<(f64, f64, f64)> {
        let d = sub(p, self.eye);
        let z = dot(d, self.fwd);
        (z > 1e-6).then(|| {
            (
                self.w as f64 / 2.0 + self.f * dot(d, self.right) / z,
                self.h as f64 / 2.0 + self.f * dot(d, self.down) / z,
                z,
            )
        })
    }
}

struct Canvas {
    rgb: Vec<[f32; 3]>,
    depth: Vec<f64>,
    w: usize,
    h: usize,
}

impl Canvas {
    /// Fills the triangle (a, b, c) (pixel x, y, depth) with `shade(u, v)` where (u, v) are the
    /// barycentric coordinates of b and c; depth-tested.
    fn triangle(&mut self, t: [(f64, f64, f64); 3], mut shade: impl FnMut(f64, f64) -> [f32; 3]) {
        let [a, b, c] = t;
        let area = (b.0 - a.0) * (c.1 - a.1) - (c.0 - a.0) * (b.1 - a.1);
        if area.abs() < 1e-12 {
            return;
        }
        let x0 = a.0.min(b.0).min(c.0).floor().max(0.0) as usize;
        let x1 = (a.0.max(b.0).max(c.0).ceil() as isize).min(self.w as isize - 1);
        let y0 = a.1.min(b.1).min(c.1).floor().max(0.0) as usize;
        let y1 = (a.1.max(b.1).max(c.1).ceil() as isize).min(self.h as isize - 1);
        if x1 < 0 || y1 < 0 {
            return;
        }
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let u = ((px - a.0) * (c.1 - a.1) - (c.0 - a.0) * (py - a.1)) / area;
                let v = ((b.0 - a.0) * (py - a.1) - (px - a.0) * (b.1 - a.1)) / area;
                if u < 0.0 || v < 0.0 || u + v > 1.0 {
                    continue;
                }
                let z = a.2 + u * (b.2 - a.2) + v * (c.2 - a.2);
                let i = y * self.w + x;
                if z < self.depth[i] {
                    self.depth[i] = z;
                    self.rgb[i] = shade(u, v);
                }
            }
        }
    }

    /// A line drawn over everything (no depth test), `width` pixels wide.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), color: [f32; 3], width: f64) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) * 2.0)
            .ceil()
            .max(1.0) as usize;
        let r = (width / 2.0).ceil() as isize;
        for s in 0..=n {
            let t = s as f64 / n as f64;
            let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            for dy in -r..=r {
                for dx in -r..=r {
                    let (px, py) = (x as isize + dx, y as isize + dy);
                    if px >= 0 && py >= 0 && (px as usize) < self.w && (py as usize) < self.h {
                        let d2 = (dx * dx + dy * dy) as f64;
                        if d2 <= (width / 2.0).powi(2) + 0.5 {
                            self.rgb[py as usize * self.w + px as usize] = color;
                        }
                    }
                }
            }
        }
    }
}

/// The six faces of a unit cube: outward normal (grid axis, sign) and the corner offsets.
const FACES: [(usize, bool); 6] = [
    (0, false),
    (0, true),
    (1, false),
    (1, true),
    (2, false),
    (2, true),
];

impl VoxelScene<'_> {
    fn world(&self, g: [f64; 3]) -> V3 {
        let mut p = self.origin;
        for (a, &ax) in self.axes.iter().enumerate() {
            p[ax] += g[a] * self.voxel_size;
        }
        p
    }

    fn occupied(&self, i: usize) -> bool {
        let l = self.labels[i];
        l != 0 && l != 255 && (l as usize) < self.colors.len() && !self.hidden.contains(&l)
    }

    fn check(&self) -> Result<()> {
        let n: usize = self.dims.iter().product();
        if self.labels.len() != n {
            bail!(
                "render: {} labels for a {:?} grid",
                self.labels.len(),
                self.dims
            )
        }
        if self.fov.is_some_and(|f| f.len() != n) {
            bail!("render: FOV mask size differs from the grid")
        }
        let mut seen = [false; 3];
        for &a in &self.axes {
            if a > 2 || seen[a] {
                bail!("render: axes {:?} are not a permutation", self.axes)
            }
            seen[a] = true;
        }
        Ok(())
    }

    /// A default oblique viewpoint: above and behind the camera (or the grid's -y side), looking
    /// at the grid centre, turned 35 degrees to the side.
    fn view(&self, w: usize, h: usize) -> View {
        let ext = self.dims.map(|d| d as f64);
        let center = self.world(scale(ext, 0.5));
        let corner = self.world(ext);
        let radius = dot(sub(corner, center), sub(corner, center))
            .sqrt()
            .max(1e-6);
        let up = norm(self.up);
        let look = match &self.frustum {
            Some(f) => {
                let far = scale(
                    add(
                        add(f.corners[0], f.corners[1]),
                        add(f.corners[2], f.corners[3]),
                    ),
                    0.25,
                );
                sub(far, f.center)
            }
            None => sub(center, self.world([ext[0] * 0.5, -ext[1], ext[2] * 0.5])),
        };
        let mut ground = sub(look, scale(up, dot(look, up)));
        if dot(ground, ground) < 1e-12 {
            ground = cross(up, [1.0, 0.0, 0.0]);
        }
        let ground = norm(ground);
        let side = norm(cross(ground, up));
        let (ca, sa) = (35f64.to_radians().cos(), 35f64.to_radians().sin());
        let back = norm(add(scale(ground, -ca), scale(side, sa)));
        let dir = norm(add(scale(back, 1.0), scale(up, 0.85)));
        let distance = radius * 2.3;
        let eye = add(center, scale(dir, distance));
        let fwd = norm(sub(center, eye));
        let right = norm(cross(fwd, up));
        let down = cross(fwd, right);
        View {
            eye,
            right,
            down,
            fwd,
            // The grid's bounding sphere fits the image's shorter side, with a margin: a
            // sphere of radius r seen from d spans f r / sqrt(d^2 - r^2) pixels each way.
            f: 0.47 * w.min(h) as f64 * (distance * distance - radius * radius).sqrt() / radius,
            w,
            h,
        }
    }

    /// Renders the scene to an RGB image of `width` x `height`.
    pub fn render(&self, width: u32, height: u32) -> Result<image::RgbImage> {
        self.check()?;
        let (w, h) = (width as usize, height as usize);
        let view = self.view(w, h);
        let mut cv = Canvas {
            rgb: vec![[1.0, 1.0, 1.0]; w * h],
            depth: vec![f64::INFINITY; w * h],
            w,
            h,
        };
        let light = norm(add(
            scale(view.fwd, -0.6),
            add(scale(norm(self.up), 0.9), scale(view.right, -0.3)),
        ));
        let [dx, dy, dz] = self.dims;
        let idx = |x: usize, y: usize, z: usize| (x * dy + y) * dz + z;
        for x in 0..dx {
            for y in 0..dy {
                for z in 0..dz {
                    let i = idx(x, y, z);
                    if !self.occupied(i) {
                        continue;
                    }
                    let base = self.colors[self.labels[i] as usize].map(|c| c as f32 / 255.0);
                    let dim = match self.fov {
                        Some(f) if !f[i] => 0.55,
                        _ => 1.0,
                    };
                    let g = [x, y, z];
                    for &(axis, pos) in &FACES {
                        // Skip faces shared with another drawn voxel.
                        let mut n = g;
                        let inside = if pos {
                            g[axis] + 1 < self.dims[axis]
                        } else {
                            g[axis] > 0
                        };
                        if inside {
                            if pos {
                                n[axis] += 1
                            } else {
                                n[axis] -= 1
                            }
                            if self.occupied(idx(n[0], n[1], n[2])) {
                                continue;
                            }
                        }
                        let mut normal = [0.0; 3];
                        normal[self.axes[axis]] = if pos { 1.0 } else { -1.0 };
                        let lo = g.map(|v| v as f64);
                        let mut c0 = lo;
                        if pos {
                            c0[axis] += 1.0;
                        }
                        let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
                        let corner = |s: f64, t: f64| {
                            let mut p = c0;
                            p[a1] += s;
                            p[a2] += t;
                            self.world(p)
                        };
                        let quad = [
                            corner(0.0, 0.0),
                            corner(1.0, 0.0),
                            corner(1.0, 1.0),
                            corner(0.0, 1.0),
                        ];
                        let mid = scale(add(quad[0], quad[2]), 0.5);
                        if dot(normal, sub(view.eye, mid)) <= 0.0 {
                            continue;
                        }
                        let Some(p) = quad
                            .iter()
                            .map(|q| view.project(*q))
                            .collect::<Option<Vec<_>>>()
                        else {
                            continue;
                        };
                        let lit = (0.45 + 0.55 * dot(normal, light).max(0.0)) as f32 * dim;
                        let color = base.map(|c| c * lit);
                        let edge = color.map(|c| c * 0.55);
                        // Two triangles; (s, t) over the face from the barycentrics for edges.
                        let shade = |s: f64, t: f64| {
                            let e = 0.07;
                            if s < e || t < e || s > 1.0 - e || t > 1.0 - e {
                                edge
                            } else {
                                color
                            }
                        };
                        cv.triangle([p[0], p[1], p[2]], |u, v| shade(u + v, v));
                        cv.triangle([p[0], p[2], p[3]], |u, v| shade(u, u + v));
                    }
                }
            }
        }
        if let Some(f) = &self.frustum {
            let ink = [0.15, 0.15, 0.2];
            let c = view.project(f.center);
            let k: Vec<_> = f.corners.iter().map(|p| view.project(*p)).collect();
            for i in 0..4 {
                if let (Some(a), Some(b)) = (k[i], k[(i + 1) % 4]) {
                    cv.line((a.0, a.1), (b.0, b.1), ink, 2.0);
                }
                if let (Some(a), Some(b)) = (c, k[i]) {
                    cv.line((a.0, a.1), (b.0, b.1), ink, 2.0);
                }
            }
        }
        let mut img = image::RgbImage::new(width, height);
        for (px, c) in img.pixels_mut().zip(&cv.rgb) {
            *px = image::Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8));
        }
        Ok(img)
    }

    /// The occupied voxel centres with their class colours as a binary PLY point cloud.
    pub fn ply(&self) -> Result<Vec<u8>> {
        self.check()?;
        let [dx, dy, dz] = self.dims;
        let mut body = Vec::new();
        let mut count = 0usize;
        for x in 0..dx {
            for y in 0..dy {
                for z in 0..dz {
                    let i = (x * dy + y) * dz + z;
                    if !self.occupied(i) {
                        continue;
                    }
                    let p = self.world([x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5]);
                    for v in p {
                        body.extend_from_slice(&(v as f32).to_le_bytes());
                    }
                    body.extend_from_slice(&self.colors[self.labels[i] as usize]);
                    body.push(self.labels[i]);
                    count += 1;
                }
            }
        }
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment monoscene-rs voxel centres\nelement vertex {count}\n\
             property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
             property uchar blue\nproperty uchar label\nend_header\n"
        );
        let mut out = header.into_bytes();
        out.extend_from_slice(&body);
        Ok(out)
    }
}

/// An image encoded as PNG.
pub fn png(img: &image::RgbImage) -> Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| ViewError::Encode("a PNG", e))?;
    Ok(buf.into_inner())
}

/// Places two images side by side (with a white gutter), e.g. prediction and ground truth.
pub fn side_by_side(a: &image::RgbImage, b: &image::RgbImage) -> image::RgbImage {
    let gap = 16;
    let (w, h) = (a.width() + gap + b.width(), a.height().max(b.height()));
    let mut out = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    image::imageops::overlay(&mut out, a, 0, 0);
    image::imageops::overlay(&mut out, b, (a.width() + gap) as i64, 0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene<'a>(
        labels: &'a [u8],
        colors: &'a [[u8; 3]],
        frustum: Option<Frustum>,
    ) -> VoxelScene<'a> {
        VoxelScene {
            labels,
            dims: [8, 4, 8],
            axes: [0, 2, 1],
            origin: [0.0; 3],
            voxel_size: 0.1,
            up: [0.0, 0.0, 1.0],
            colors,
            fov: None,
            frustum,
            hidden: &[],
        }
    }

    #[test]
    fn renders_occupied_voxels_in_their_class_colours() {
        let colors = [[0, 0, 0], [200, 30, 30], [30, 200, 30]];
        let mut labels = vec![0u8; 8 * 4 * 8];
        // A floor (class 2) and one red block (class 1); one unknown voxel (not drawn).
        for x in 0..8 {
            for y in 0..8 {
                labels[(x * 4) * 8 + y] = 2;
            }
        }
        labels[(3 * 4 + 1) * 8 + 3] = 1;
        labels[(5 * 4 + 2) * 8 + 5] = 255;
        let img = scene(&labels, &colors, None).render(160, 120).unwrap();
        let px: Vec<_> = img.pixels().map(|p| p.0).collect();
        let greenish = px
            .iter()
            .filter(|p| p[1] > p[0] + 50 && p[1] > p[2] + 50)
            .count();
        let reddish = px
            .iter()
            .filter(|p| p[0] > p[1] + 50 && p[0] > p[2] + 50)
            .count();
        let white = px.iter().filter(|p| **p == [255, 255, 255]).count();
        assert!(greenish > 500, "floor visible: {greenish}");
        assert!(reddish > 10, "block visible: {reddish}");
        assert!(white > 1000, "background stays white: {white}");
    }

    #[test]
    fn draws_the_frustum_and_writes_ply() {
        let colors = [[0, 0, 0], [200, 30, 30]];
        let labels = vec![1u8; 8 * 4 * 8];
        let pose = [
            [1.0, 0.0, 0.0, 0.4],
            [0.0, 0.0, 1.0, -1.0],
            [0.0, -1.0, 0.0, 0.2],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let f = Frustum::pinhole([100.0, 100.0, 80.0, 60.0], (160, 120), &pose, 1.5);
        let img = scene(&labels, &colors, Some(f)).render(160, 120).unwrap();
        let dark = img.pixels().filter(|p| p.0 == [38, 38, 51]).count();
        assert!(dark > 50, "frustum lines drawn: {dark}");
        let bytes = scene(&labels, &colors, None).ply().unwrap();
        let text = String::from_utf8_lossy(&bytes[..200]);
        assert!(text.contains("element vertex 256"), "{text}");
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        assert_eq!(bytes.len() - header_end, 256 * 16);
    }

    #[test]
    fn rejects_inconsistent_input() {
        let colors = [[0, 0, 0]];
        let labels = vec![0u8; 5];
        assert!(scene(&labels, &colors, None).render(10, 10).is_err());
    }
}
