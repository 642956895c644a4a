//! A direct f64 transcription of the loss definitions (one voxel, one class at a time), used
//! as an independent oracle in the edge-case tests.
#![allow(dead_code)]
// Index loops mirror the formulas.
#![allow(clippy::needless_range_loop)]

/// Softmax over classes of `(C, V)` logits (class-major, one batch item), per voxel.
pub fn softmax(logits: &[f64], c: usize, v: usize) -> Vec<Vec<f64>> {
    (0..v)
        .map(|vi| {
            let z: Vec<f64> = (0..c).map(|ci| logits[ci * v + vi]).collect();
            let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = z.iter().map(|x| (x - m).exp()).collect();
            let s: f64 = e.iter().sum();
            e.iter().map(|x| x / s).collect()
        })
        .collect()
}

fn bce1(x: f64) -> f64 {
    -x.ln().max(-100.0)
}

/// `probs[voxel][class]`, `labels[voxel]` (255 = unknown) over the whole batch.
pub fn sem_scal(probs: &[Vec<f64>], labels: &[u8], c: usize) -> f64 {
    let known: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] != 255).collect();
    let (mut loss, mut count) = (0.0, 0.0);
    for k in 0..c {
        let n_k = known.iter().filter(|&&i| labels[i] as usize == k).count() as f64;
        if n_k == 0.0 {
            continue;
        }
        count += 1.0;
        let nom: f64 = known
            .iter()
            .filter(|&&i| labels[i] as usize == k)
            .map(|&i| probs[i][k])
            .sum();
        let sum_p: f64 = known.iter().map(|&i| probs[i][k]).sum();
        if sum_p > 0.0 {
            loss += bce1(nom / sum_p);
        }
        loss += bce1(nom / n_k);
        let neg = known.len() as f64 - n_k;
        if neg > 0.0 {
            let tn: f64 = known
                .iter()
                .filter(|&&i| labels[i] as usize != k)
                .map(|&i| 1.0 - probs[i][k])
                .sum();
            loss += bce1(tn / neg);
        }
    }
    if count == 0.0 {
        0.0
    } else {
        loss / count
    }
}

/// Geometric SCAL with the crate's documented handling of an absent side.
pub fn geo_scal(probs: &[Vec<f64>], labels: &[u8]) -> f64 {
    let known: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] != 255).collect();
    let occ: Vec<usize> = known.iter().copied().filter(|&i| labels[i] != 0).collect();
    let empty: Vec<usize> = known.iter().copied().filter(|&i| labels[i] == 0).collect();
    let mut loss = 0.0;
    if !occ.is_empty() {
        let inter: f64 = occ.iter().map(|&i| 1.0 - probs[i][0]).sum();
        let nonempty: f64 = known.iter().map(|&i| 1.0 - probs[i][0]).sum();
        if nonempty > 0.0 {
            loss += bce1(inter / nonempty);
        }
        loss += bce1(inter / occ.len() as f64);
    }
    if !empty.is_empty() {
        let spec: f64 = empty.iter().map(|&i| probs[i][0]).sum::<f64>() / empty.len() as f64;
        loss += bce1(spec);
    }
    loss
}

pub fn ce(probs: &[Vec<f64>], labels: &[u8], weights: &[f64]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (p, &y) in probs.iter().zip(labels) {
        if y != 255 {
            num -= weights[y as usize] * p[y as usize].ln();
            den += weights[y as usize];
        }
    }
    if den == 0.0 {
        0.0
    } else {
        num / den
    }
}

/// `members[voxel]`: the frustums of each voxel; `counts[f][c]` summed over the batch.
pub fn frustum(probs: &[Vec<f64>], members: &[Vec<usize>], counts: &[Vec<f64>]) -> f64 {
    let c = counts.first().map_or(0, Vec::len);
    let (mut loss, mut used) = (0.0, 0.0);
    for (f, cnt) in counts.iter().enumerate() {
        let mut q = vec![0.0; c];
        let mut any = false;
        for (p, m) in probs.iter().zip(members) {
            if m.contains(&f) {
                any = true;
                for k in 0..c {
                    q[k] += p[k];
                }
            }
        }
        let total_cnt: f64 = cnt.iter().sum();
        let total_p: f64 = q.iter().sum();
        if !any || total_cnt <= 0.0 || total_p <= 0.0 {
            continue;
        }
        used += 1.0;
        for k in 0..c {
            let t = cnt[k] / total_cnt;
            if t > 0.0 {
                loss += t * (t.ln() - (q[k] / total_p).ln());
            }
        }
    }
    if used == 0.0 {
        0.0
    } else {
        loss / used
    }
}

/// Relation BCE: `x[b][r][s][n]` flattened row-major, `y[b][r][n][s]` flattened; relations
/// without positives get pos_weight 1.
pub fn relation(x: &[f64], y: &[f64], b: usize, r: usize, s: usize, n: usize) -> f64 {
    let mut pw = vec![0.0; r];
    for (ri, w) in pw.iter_mut().enumerate() {
        let (mut pos, mut neg) = (0.0, 0.0);
        for bi in 0..b {
            for j in 0..n * s {
                let v = y[(bi * r + ri) * n * s + j];
                if v == 0.0 {
                    neg += 1.0;
                } else {
                    pos += v;
                }
            }
        }
        *w = if pos == 0.0 { 1.0 } else { neg / pos };
    }
    let mut total = 0.0;
    for bi in 0..b {
        for ri in 0..r {
            for si in 0..s {
                for ni in 0..n {
                    let xv = x[((bi * r + ri) * s + si) * n + ni];
                    let yv = y[((bi * r + ri) * n + ni) * s + si];
                    let sp_neg = (1.0 + (-xv).exp()).ln(); // softplus(-x)
                    total += pw[ri] * yv * sp_neg + (1.0 - yv) * (sp_neg + xv);
                }
            }
        }
    }
    total / (b * r * s * n) as f64
}
