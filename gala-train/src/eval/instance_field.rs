//! Quality of a rendered instance field against ground-truth instance ids: the mean
//! cosine similarity of pixel pairs inside one instance and across two instances (a good
//! field is near 1 within and low across; SAM-mask contrast training should open the gap).

use crate::rng::Rng;

/// Mean cosine of unit features over random pixel pairs in the same instance and in
/// different instances, `(within, across, pairs)`; `None` without both kinds of pairs.
/// `features [P][d]`, `ids [P]` (< 0 = ignored).
pub fn cosine_contrast(
    features: &[f32],
    d: usize,
    ids: &[i32],
    pairs: usize,
    rng: &mut Rng,
) -> Option<(f64, f64, usize)> {
    let px: Vec<usize> = (0..ids.len()).filter(|&p| ids[p] >= 0).collect();
    if px.len() < 2 || d == 0 {
        return None;
    }
    let unit = |p: usize| -> Vec<f64> {
        let f = &features[p * d..(p + 1) * d];
        let n = f
            .iter()
            .map(|&x| (x as f64) * (x as f64))
            .sum::<f64>()
            .sqrt()
            .max(1e-12);
        f.iter().map(|&x| x as f64 / n).collect()
    };
    // Pairs within: a random pixel and a random pixel of its own instance.
    let mut by_id: std::collections::BTreeMap<i32, Vec<usize>> = Default::default();
    for &p in &px {
        by_id.entry(ids[p]).or_default().push(p);
    }
    let (mut w, mut nw, mut a, mut na) = (0.0, 0usize, 0.0, 0usize);
    for _ in 0..pairs {
        let p = px[rng.below(px.len())];
        let same = &by_id[&ids[p]];
        let q = same[rng.below(same.len())];
        let r = px[rng.below(px.len())];
        let (up, uq, ur) = (unit(p), unit(q), unit(r));
        if q != p {
            w += up.iter().zip(&uq).map(|(x, y)| x * y).sum::<f64>();
            nw += 1;
        }
        if ids[r] != ids[p] {
            a += up.iter().zip(&ur).map(|(x, y)| x * y).sum::<f64>();
            na += 1;
        }
    }
    (nw > 0 && na > 0).then(|| (w / nw as f64, a / na as f64, nw + na))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separated_and_collapsed_fields() {
        let ids: Vec<i32> = (0..400).map(|p| p / 100).collect();
        // One axis per instance: within 1, across 0.
        let sep: Vec<f32> = (0..400)
            .flat_map(|p| (0..4).map(move |c| if c == p / 100 { 1.0 } else { 0.0 }))
            .collect();
        let (w, a, _) = cosine_contrast(&sep, 4, &ids, 2000, &mut Rng::new(1)).unwrap();
        assert!((w - 1.0).abs() < 1e-12 && a.abs() < 1e-12);
        // Every pixel the same: within = across = 1.
        let same = vec![0.5f32; 1600];
        let (w, a, _) = cosine_contrast(&same, 4, &ids, 2000, &mut Rng::new(1)).unwrap();
        assert!((w - 1.0).abs() < 1e-9 && (a - 1.0).abs() < 1e-9);
        assert!(cosine_contrast(&same, 4, &vec![0; 400], 100, &mut Rng::new(1)).is_none());
    }
}
