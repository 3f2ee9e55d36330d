//! Rigid-body geometry: least-squares rigid transforms (Horn's quaternion method, solved as
//! in QCP, with Kabsch on nalgebra's SVD where that is ill-conditioned; always a proper
//! rotation) and body templates (iterative generalised-Procrustes alignment with a
//! per-marker median in body coordinates, robust to outliers).
//!
//! The rotation is written here rather than taken from nalgebra's SVD alone: every stage fits
//! every frame of every body, and the PCA candidate every training frame of every local
//! frame it tries, and nalgebra's 3 x 3 SVD (a general symmetric eigensolver on H'H) was a
//! quarter of the stages' time and of the candidate's. No crate offers QCP for nalgebra.
//!
//! Naming follows `world_from_body`: a transform that maps body coordinates into the world.

use crate::model::stats::median;
use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Quaternion, Rotation3, Similarity3, Translation3,
    UnitQuaternion, Vector3,
};

/// A fitted rigid transform and how well it fits.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidFit {
    pub world_from_body: Isometry3<f64>,
    /// Root mean square distance between the transformed body points and the world points.
    pub rms_mm: f64,
}

/// The second principal spread of points, in mm (the root mean square distance from their
/// best-fitting line): near 0 for collinear markers, whose rotation about their line a fit
/// cannot determine. It depends on the body points only, so callers cache it per marker set.
pub fn spread_mm(points: &[Point3<f64>]) -> f64 {
    let n = points.len();
    if n < 2 {
        return 0.0;
    }
    let c = points.iter().fold(Vector3::zeros(), |a, q| a + q.coords) / n as f64;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let mut ev: Vec<f64> = cov
        .symmetric_eigenvalues()
        .iter()
        .map(|&e| (e.max(0.0) / n as f64).sqrt())
        .collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    ev[1]
}

/// The core Kabsch and Umeyama share: both centroids, the proper rotation (no reflection)
/// that best maps the centred body points onto the centred world points, the trace of D S
/// (Umeyama's numerator of the scale) and the sum of the centred body points' squared norms.
struct Alignment {
    body_centroid: Vector3<f64>,
    world_centroid: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
    trace: f64,
    body_variance: f64,
}

fn align(body: &[Point3<f64>], world: &[Point3<f64>]) -> Option<Alignment> {
    align_weighted(body, world, None)
}

/// [`align`] with a weight per pair (the weighted centroids and cross-covariance); `None`
/// weighs every pair 1 without allocating (the per-frame fits).
fn align_weighted(
    body: &[Point3<f64>],
    world: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Option<Alignment> {
    let n = body.len();
    if n < 3 || world.len() != n || weights.is_some_and(|w| w.len() != n) {
        return None;
    }
    let weight = |i: usize| weights.map_or(1.0, |w| w[i]);
    let total: f64 = (0..n).map(weight).sum();
    if !(total.is_finite() && total > 0.0) || (0..n).any(|i| weight(i) < 0.0) {
        return None;
    }
    let centroid = |p: &[Point3<f64>]| {
        p.iter()
            .enumerate()
            .fold(Vector3::zeros(), |a, (i, q)| a + q.coords * weight(i))
            / total
    };
    let (cb, cw) = (centroid(body), centroid(world));
    let mut h = Matrix3::zeros();
    let (mut body_variance, mut world_variance) = (0.0, 0.0);
    for (i, (b, w)) in body.iter().zip(world).enumerate() {
        let k = weight(i);
        let (db, dw) = (b.coords - cb, w.coords - cw);
        h += k * db * dw.transpose();
        body_variance += k * db.norm_squared();
        world_variance += k * dw.norm_squared();
    }
    let (rotation, trace) =
        horn_rotation(&h, (body_variance + world_variance) / 2.0).or_else(|| svd_rotation(&h))?;
    Some(Alignment {
        body_centroid: cb,
        world_centroid: cw,
        rotation,
        trace,
        body_variance,
    })
}

/// [`horn_rotation`]'s result by Kabsch on nalgebra's SVD of `h`, reflection-safe: where the
/// quaternion's eigenvalue is ill-separated (None if the SVD fails).
fn svd_rotation(h: &Matrix3<f64>) -> Option<(UnitQuaternion<f64>, f64)> {
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (v_t.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = v_t.transpose() * d * u.transpose();
    Some((
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
        (0..3).map(|i| svd.singular_values[i] * d[(i, i)]).sum(),
    ))
}

/// The rotation's eigenvalue must be separated from the next by at least this share of the
/// bound on them for [`horn_rotation`] to take it (else the SVD decides).
const HORN_MIN_GAP: f64 = 1e-3;

/// The proper rotation that best maps centred body points onto centred world points, from
/// their cross-covariance `h` (the sum of body x world'), and its score (the largest
/// eigenvalue of Horn's 4 x 4 key matrix: the trace of D S in Umeyama's terms). `bound` is
/// half the two point sets' summed squared norms, which no eigenvalue exceeds.
///
/// Horn 1987 (J. Opt. Soc. Am. A 4(4)): the rotation's quaternion is the key matrix's
/// eigenvector of its largest eigenvalue. As in QCP (Theobald 2005, Acta Cryst. A61; Liu,
/// Agrafiotis & Theobald 2010, J. Comput. Chem. 31), the eigenvalue is found by Newton's
/// method on the characteristic polynomial from `bound` (from above it converges
/// monotonically) and the eigenvector is the adjugate's largest column. None where that
/// eigenvalue is not separated from the next by [`HORN_MIN_GAP`] of the bound (collinear or
/// coincident points), where the eigenvector is ill-determined.
fn horn_rotation(h: &Matrix3<f64>, bound: f64) -> Option<(UnitQuaternion<f64>, f64)> {
    let (sxx, sxy, sxz) = (h[(0, 0)], h[(0, 1)], h[(0, 2)]);
    let (syx, syy, syz) = (h[(1, 0)], h[(1, 1)], h[(1, 2)]);
    let (szx, szy, szz) = (h[(2, 0)], h[(2, 1)], h[(2, 2)]);
    #[rustfmt::skip]
    let key = Matrix4::new(
        sxx + syy + szz, syz - szy,        szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz,  sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,        -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,        syz + szy,        -sxx - syy + szz,
    );
    // det(key - x I) = x^4 + c2 x^2 + c1 x + c0 (the key matrix has no trace).
    let c2 = -2.0 * h.norm_squared();
    let c1 = -8.0 * h.determinant();
    let c0 = key.determinant();
    if !(bound.is_finite() && bound > 0.0 && c0.is_finite()) {
        return None;
    }
    let mut x = bound;
    for _ in 0..50 {
        let value = ((x * x + c2) * x + c1) * x + c0;
        let slope = (4.0 * x * x + 2.0 * c2) * x + c1;
        if slope <= 0.0 {
            return None;
        }
        let step = value / slope;
        x -= step;
        if step.abs() <= 1e-14 * bound {
            break;
        }
    }
    // At the root the slope is the product of the eigenvalue's distances to the other three,
    // each at most twice the bound.
    let slope = (4.0 * x * x + 2.0 * c2) * x + c1;
    // (Written so that a NaN slope fails too.)
    if slope.partial_cmp(&(HORN_MIN_GAP * (2.0 * bound).powi(3)))
        != Some(std::cmp::Ordering::Greater)
    {
        return None;
    }
    // The adjugate of key - x I is slope q q': its largest column is q, scaled.
    let a = key - Matrix4::identity() * x;
    let others =
        |skip: usize| -> [usize; 3] { std::array::from_fn(|i| i + usize::from(i >= skip)) };
    let minor = |skip_r: usize, skip_c: usize| {
        let (rows, cols) = (others(skip_r), others(skip_c));
        Matrix3::from_fn(|i, j| a[(rows[i], cols[j])]).determinant()
    };
    let column = |c: usize| {
        nalgebra::Vector4::from_fn(|r, _| {
            let sign = if (r + c).is_multiple_of(2) { 1.0 } else { -1.0 };
            sign * minor(r, c)
        })
    };
    let q = (0..4)
        .map(column)
        .max_by(|p, q| p.norm_squared().total_cmp(&q.norm_squared()))?;
    if !(q.norm_squared() > 0.0 && q.iter().all(|v| v.is_finite())) {
        return None;
    }
    let rotation = UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]));
    Some((rotation, x))
}

/// The root mean square distance between the mapped body points and the world points.
fn rms_mm(
    body: &[Point3<f64>],
    world: &[Point3<f64>],
    map: impl Fn(&Point3<f64>) -> Point3<f64>,
) -> f64 {
    (body
        .iter()
        .zip(world)
        .map(|(b, w)| (map(b) - w).norm_squared())
        .sum::<f64>()
        / body.len().max(1) as f64)
        .sqrt()
}

/// The least-squares rigid transform taking `body[i]` onto `world[i]` (Kabsch), or `None` for
/// fewer than 3 pairs or mismatched lengths. The rotation is proper (no reflection).
pub fn fit_rigid(body: &[Point3<f64>], world: &[Point3<f64>]) -> Option<RigidFit> {
    Some(rigid_fit(&align(body, world)?, body, world))
}

/// The rigid transform of an alignment and its (unweighted) fit.
fn rigid_fit(a: &Alignment, body: &[Point3<f64>], world: &[Point3<f64>]) -> RigidFit {
    let translation = a.world_centroid - a.rotation * a.body_centroid;
    let world_from_body = Isometry3::from_parts(Translation3::from(translation), a.rotation);
    RigidFit {
        world_from_body,
        rms_mm: rms_mm(body, world, |b| world_from_body * b),
    }
}

/// [`fit_rigid`] with a weight per pair: pairs that are known to hold better (a neighbour
/// whose distance to the fitted marker hardly varies) count more. `rms_mm` is unweighted.
pub fn fit_rigid_weighted(
    body: &[Point3<f64>],
    world: &[Point3<f64>],
    weights: &[f64],
) -> Option<RigidFit> {
    Some(rigid_fit(
        &align_weighted(body, world, Some(weights))?,
        body,
        world,
    ))
}

/// A fitted similarity transform (rotation, translation and uniform scale): one person's
/// body template onto another's.
#[derive(Clone, Debug, PartialEq)]
pub struct SimilarityFit {
    pub world_from_body: Similarity3<f64>,
    pub scale: f64,
    pub rms_mm: f64,
}

/// The least-squares similarity transform taking `body[i]` onto `world[i]` (Umeyama 1991),
/// or `None` for fewer than 3 pairs, mismatched lengths or coincident body points.
pub fn fit_similarity(body: &[Point3<f64>], world: &[Point3<f64>]) -> Option<SimilarityFit> {
    let a = align(body, world)?;
    if a.body_variance <= f64::EPSILON {
        return None;
    }
    let scale = a.trace / a.body_variance;
    let translation = a.world_centroid - scale * (a.rotation * a.body_centroid);
    let world_from_body =
        Similarity3::from_parts(Translation3::from(translation), a.rotation, scale);
    Some(SimilarityFit {
        world_from_body,
        scale,
        rms_mm: rms_mm(body, world, |b| world_from_body * b),
    })
}

/// A rigid body's template: each marker's position in body coordinates (None for a marker
/// never seen together with enough others), and its spread.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Template {
    pub markers_in_body: Vec<Option<Point3<f64>>>,
    /// Median distance, per marker, between the template and the aligned observations (mm):
    /// about the soft-tissue jitter for a good body.
    pub spread_mm: Vec<Option<f64>>,
    /// Frames that had enough markers to be used.
    pub frames_used: usize,
}

/// Builds a template from frames of one body's markers (`frames[f][k]`, None where missing):
/// frames with at least `min_markers` present are aligned iteratively onto the current
/// template (generalised Procrustes), and each marker's template position is the per-axis
/// median of its aligned positions, which shrugs off LED jumps that a mean would follow.
pub fn build_template(
    frames: &[Vec<Option<Point3<f64>>>],
    min_markers: usize,
    iterations: usize,
) -> Template {
    let k = frames.first().map_or(0, Vec::len);
    let usable: Vec<&Vec<Option<Point3<f64>>>> = frames
        .iter()
        .filter(|f| f.iter().flatten().count() >= min_markers.max(3))
        .collect();
    let empty = Template {
        markers_in_body: vec![None; k],
        spread_mm: vec![None; k],
        frames_used: 0,
    };
    // Start from the frame with the most markers, in its own centred coordinates.
    let Some(first) = usable.iter().max_by_key(|f| f.iter().flatten().count()) else {
        return empty;
    };
    let c = first
        .iter()
        .flatten()
        .fold(Vector3::zeros(), |a, p| a + p.coords)
        / first.iter().flatten().count() as f64;
    let mut template: Vec<Option<Point3<f64>>> = first
        .iter()
        .map(|p| p.map(|p| Point3::from(p.coords - c)))
        .collect();
    for _ in 0..iterations.max(1) {
        let mut aligned: Vec<[Vec<f64>; 3]> = (0..k).map(|_| Default::default()).collect();
        for f in &usable {
            let (b, w): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
                (0..k).filter_map(|i| Some((template[i]?, f[i]?))).unzip();
            let Some(fit) = fit_rigid(&b, &w) else {
                continue;
            };
            let body_from_world = fit.world_from_body.inverse();
            for i in 0..k {
                if let Some(p) = f[i] {
                    let q = body_from_world * p;
                    for a in 0..3 {
                        aligned[i][a].push(q[a]);
                    }
                }
            }
        }
        let new: Vec<Option<Point3<f64>>> = aligned
            .iter_mut()
            .map(|axes| {
                let x = median(&mut axes[0])?;
                let y = median(&mut axes[1])?;
                let z = median(&mut axes[2])?;
                Some(Point3::new(x, y, z))
            })
            .collect();
        template = new;
    }
    // Spread: median distance of the aligned observations from the final template.
    let mut dists: Vec<Vec<f64>> = vec![Vec::new(); k];
    let mut used = 0;
    for f in &usable {
        let (b, w): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
            (0..k).filter_map(|i| Some((template[i]?, f[i]?))).unzip();
        let Some(fit) = fit_rigid(&b, &w) else {
            continue;
        };
        used += 1;
        for i in 0..k {
            if let (Some(t), Some(p)) = (template[i], f[i]) {
                dists[i].push((fit.world_from_body * t - p).norm());
            }
        }
    }
    let spread = dists.iter_mut().map(|d| median(d)).collect();
    Template {
        markers_in_body: template,
        spread_mm: spread,
        frames_used: used,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn body() -> Vec<Point3<f64>> {
        vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(100.0, 0.0, 0.0),
            Point3::new(0.0, 80.0, 0.0),
            Point3::new(30.0, 20.0, 60.0),
        ]
    }

    fn random_pose(rng: &mut impl Rng) -> Isometry3<f64> {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        Isometry3::new(
            Vector3::new(
                rng.random_range(-3000.0..3000.0),
                rng.random_range(-3000.0..3000.0),
                rng.random_range(0.0..2000.0),
            ),
            axis.normalize() * rng.random_range(0.0..3.0),
        )
    }

    /// The rotation by [`svd_rotation`] alone, as the fits were before [`horn_rotation`].
    fn svd_fit(body: &[Point3<f64>], world: &[Point3<f64>]) -> UnitQuaternion<f64> {
        let n = body.len() as f64;
        let cb = body.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
        let cw = world.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
        let h = body.iter().zip(world).fold(Matrix3::zeros(), |h, (b, w)| {
            h + (b.coords - cb) * (w.coords - cw).transpose()
        });
        svd_rotation(&h).unwrap().0
    }

    #[test]
    fn the_quaternion_fit_is_the_svd_fit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut quaternion = 0;
        for trial in 0..2000 {
            // Three to six markers, some nearly planar, some mirrored by noise as large as
            // the body (where the best proper rotation is far from any that fits).
            let k = 3 + trial % 4;
            let body: Vec<Point3<f64>> = (0..k)
                .map(|_| {
                    Point3::new(
                        rng.random_range(-100.0..100.0),
                        rng.random_range(-100.0..100.0),
                        rng.random_range(-100.0..100.0) * if trial % 3 == 0 { 0.01 } else { 1.0 },
                    )
                })
                .collect();
            let pose = random_pose(&mut rng);
            let noise = [0.0, 1.0, 30.0, 150.0][trial % 4];
            let world: Vec<Point3<f64>> = body
                .iter()
                .map(|b| pose * b + Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)) * noise)
                .collect();
            let a = align(&body, &world).unwrap();
            let expected = svd_fit(&body, &world);
            assert!(
                a.rotation.angle_to(&expected) < 1e-9,
                "trial {trial}: {} rad apart",
                a.rotation.angle_to(&expected)
            );
            // The score is the trace of the rotated cross-covariance.
            let n = k as f64;
            let cb = body.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
            let cw = world.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
            let score: f64 = body
                .iter()
                .zip(&world)
                .map(|(b, w)| (a.rotation * (b.coords - cb)).dot(&(w.coords - cw)))
                .sum();
            assert!(
                (a.trace - score).abs() < 1e-9 * score.abs().max(1.0),
                "trial {trial}"
            );
            let h = body.iter().zip(&world).fold(Matrix3::zeros(), |h, (b, w)| {
                h + (b.coords - cb) * (w.coords - cw).transpose()
            });
            let bound = (body
                .iter()
                .map(|b| (b.coords - cb).norm_squared())
                .sum::<f64>()
                + world
                    .iter()
                    .map(|w| (w.coords - cw).norm_squared())
                    .sum::<f64>())
                / 2.0;
            quaternion += usize::from(horn_rotation(&h, bound).is_some());
        }
        // The quaternion decided nearly every one (the SVD the ill-conditioned: 12 here), within
        // 2.3e-11 rad of the SVD.
        assert!(quaternion > 1900, "{quaternion} of 2000 by the quaternion");
        // Collinear points leave the rotation about their line open: the SVD decides.
        let line: Vec<Point3<f64>> = (0..4)
            .map(|i| Point3::new(i as f64 * 30.0, 0.0, 0.0))
            .collect();
        let c = line.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / 4.0;
        let h = line.iter().fold(Matrix3::zeros(), |h, p| {
            h + (p.coords - c) * (p.coords - c).transpose()
        });
        assert!(
            horn_rotation(&h, line.iter().map(|p| (p.coords - c).norm_squared()).sum()).is_none()
        );
        assert!(align(&line, &line).is_some());
    }

    #[test]
    fn weights_favour_the_pairs_that_hold() {
        // Four points moved rigidly, one of them then displaced 30 mm: unweighted, the fit
        // spreads the error over all; with that point's weight near zero, the others fit
        // exactly. Equal weights are the plain fit.
        let b = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(100.0, 0.0, 0.0),
            Point3::new(0.0, 80.0, 0.0),
            Point3::new(30.0, 40.0, 60.0),
        ];
        let t = Isometry3::new(Vector3::new(10.0, -20.0, 5.0), Vector3::new(0.2, -0.4, 0.9));
        let mut w: Vec<Point3<f64>> = b.iter().map(|p| t * p).collect();
        w[3].x += 30.0;
        let plain = fit_rigid(&b, &w).unwrap();
        let same = fit_rigid_weighted(&b, &w, &[2.0; 4]).unwrap();
        assert!(
            (plain.world_from_body.to_homogeneous() - same.world_from_body.to_homogeneous()).norm()
                < 1e-9
        );
        let weighted = fit_rigid_weighted(&b, &w, &[1.0, 1.0, 1.0, 1e-9]).unwrap();
        for k in 0..3 {
            assert!((weighted.world_from_body * b[k] - w[k]).norm() < 1e-4);
            assert!((plain.world_from_body * b[k] - w[k]).norm() > 1.0);
        }
        assert!(fit_rigid_weighted(&b, &w, &[1.0, 1.0, -1.0, 1.0]).is_none());
        assert!(fit_rigid_weighted(&b, &w, &[1.0; 3]).is_none());
    }

    #[test]
    fn kabsch_recovers_the_pose_exactly() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let pose = random_pose(&mut rng);
            let world: Vec<Point3<f64>> = body().iter().map(|p| pose * p).collect();
            let fit = fit_rigid(&body(), &world).unwrap();
            assert!(fit.rms_mm < 1e-9, "{}", fit.rms_mm);
            for (b, w) in body().iter().zip(&world) {
                assert!((fit.world_from_body * b - w).norm() < 1e-9);
            }
            assert!(
                fit.world_from_body
                    .rotation
                    .to_rotation_matrix()
                    .matrix()
                    .determinant()
                    > 0.0
            );
        }
    }

    #[test]
    fn a_mirrored_body_gets_a_proper_rotation_not_a_reflection() {
        let mirrored: Vec<Point3<f64>> =
            body().iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let fit = fit_rigid(&body(), &mirrored).unwrap();
        assert!(
            (fit.world_from_body
                .rotation
                .to_rotation_matrix()
                .matrix()
                .determinant()
                - 1.0)
                .abs()
                < 1e-9
        );
        assert!(fit.rms_mm > 1.0, "a reflection cannot be fitted exactly");
    }

    #[test]
    fn similarity_recovers_pose_and_scale() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let b = body();
        for scale in [0.8, 1.0, 1.17] {
            let pose = random_pose(&mut rng);
            let w: Vec<Point3<f64>> = b
                .iter()
                .map(|p| pose * Point3::from(p.coords * scale))
                .collect();
            let fit = fit_similarity(&b, &w).unwrap();
            assert!((fit.scale - scale).abs() < 1e-9, "{} vs {scale}", fit.scale);
            assert!(fit.rms_mm < 1e-9);
        }
        assert!(fit_similarity(&b[..2], &b[..2]).is_none());
        let same = vec![Point3::origin(); 3];
        assert!(fit_similarity(&same, &same).is_none());
    }

    #[test]
    fn collinear_markers_show_no_spread() {
        let line: Vec<Point3<f64>> = (0..3)
            .map(|i| Point3::new(i as f64 * 50.0, 0.0, 0.0))
            .collect();
        assert!(spread_mm(&line) < 1e-9);
        assert!(spread_mm(&body()) > 10.0);
        assert!(fit_rigid(&line[..2], &line[..2]).is_none());
    }

    #[test]
    fn template_median_ignores_gross_outliers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut frames = Vec::new();
        for f in 0..400 {
            let pose = random_pose(&mut rng);
            let mut obs: Vec<Option<Point3<f64>>> = body()
                .iter()
                .map(|p| {
                    let n = Vector3::new(
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                    );
                    Some(pose * p + n)
                })
                .collect();
            if f % 10 == 0 {
                obs[3] = obs[3].map(|p| p + Vector3::new(200.0, 0.0, 0.0)); // LED jump
            }
            if f % 7 == 0 {
                obs[1] = None; // occluded
            }
            frames.push(obs);
        }
        let t = build_template(&frames, 3, 3);
        assert!(t.frames_used >= 390);
        // The template is the body up to a rigid motion: compare inter-marker distances.
        let tm: Vec<Point3<f64>> = t.markers_in_body.iter().map(|p| p.unwrap()).collect();
        for i in 0..4 {
            for j in i + 1..4 {
                let want = (body()[i] - body()[j]).norm();
                let got = (tm[i] - tm[j]).norm();
                assert!((want - got).abs() < 0.3, "{i}-{j}: {got} vs {want}");
            }
        }
        assert!(
            t.spread_mm.iter().all(|s| s.unwrap() < 1.0),
            "{:?}",
            t.spread_mm
        );
    }
}
