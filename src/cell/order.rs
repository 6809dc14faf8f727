//! The order of the picks over a whole board: the sequence with the least travel of the hand, from where it is to
//! an object, from there to that object's bin, from the bin to the next object. Exact (every order considered, by
//! dynamic programming over the subsets already picked) for up to [`EXACT_MAX`] objects, nearest next beyond that.
//! Distances are straight lines between the grasp and drop points (mm). Pure: no I/O.

use nalgebra::Point3;

/// Objects up to which the order is exact: 2^12 subsets times 12 * 12 steps, well under a millisecond.
pub const EXACT_MAX: usize = 12;

/// One object to pick: where it is grasped and where its bin's drop point is (robot frame, mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stop {
    pub grasp_mm: Point3<f64>,
    pub drop_mm: Point3<f64>,
}

/// The travel (mm) of picking `stops` in the order `order` (indices into `stops`) from the hand at `hand_mm`.
pub fn travel_mm(hand_mm: &Point3<f64>, stops: &[Stop], order: &[usize]) -> f64 {
    let mut at = *hand_mm;
    let mut total = 0.0;
    for &i in order {
        total += (stops[i].grasp_mm - at).norm() + carry_mm(&stops[i]);
        at = stops[i].drop_mm;
    }
    total
}

/// The order (indices into `stops`) with the least travel from the hand at `hand_mm`.
pub fn least_travel(hand_mm: &Point3<f64>, stops: &[Stop]) -> Vec<usize> {
    if stops.len() <= EXACT_MAX {
        exact(hand_mm, stops)
    } else {
        nearest_next(hand_mm, stops)
    }
}

/// From an object to its bin.
fn carry_mm(stop: &Stop) -> f64 {
    (stop.drop_mm - stop.grasp_mm).norm()
}

/// Held and Karp's dynamic programme: `best[set][last]` is the least travel that picks the objects of `set`
/// ending with `last`; the answer is the cheapest full set, walked back.
fn exact(hand_mm: &Point3<f64>, stops: &[Stop]) -> Vec<usize> {
    let n = stops.len();
    if n == 0 {
        return Vec::new();
    }
    let full = (1usize << n) - 1;
    let mut best = vec![f64::INFINITY; (full + 1) * n];
    let mut from = vec![usize::MAX; (full + 1) * n];
    for i in 0..n {
        best[(1 << i) * n + i] = (stops[i].grasp_mm - hand_mm).norm() + carry_mm(&stops[i]);
    }
    for set in 1..=full {
        for last in (0..n).filter(|&i| set & (1 << i) != 0) {
            let here = best[set * n + last];
            if !here.is_finite() {
                continue;
            }
            for next in (0..n).filter(|&j| set & (1 << j) == 0) {
                let cost = here + (stops[next].grasp_mm - stops[last].drop_mm).norm() + carry_mm(&stops[next]);
                let k = (set | 1 << next) * n + next;
                if cost < best[k] {
                    (best[k], from[k]) = (cost, last);
                }
            }
        }
    }
    let mut last = (0..n).min_by(|&a, &b| best[full * n + a].total_cmp(&best[full * n + b])).unwrap_or(0);
    let mut set = full;
    let mut order = Vec::with_capacity(n);
    while set != 0 {
        order.push(last);
        let before = from[set * n + last];
        set &= !(1 << last);
        last = before;
    }
    order.reverse();
    order
}

/// Each time the object nearest to where the hand is (at first the hand, then the last object's bin).
fn nearest_next(hand_mm: &Point3<f64>, stops: &[Stop]) -> Vec<usize> {
    let mut left: Vec<usize> = (0..stops.len()).collect();
    let mut at = *hand_mm;
    let mut order = Vec::with_capacity(stops.len());
    while let Some(k) = (0..left.len())
        .min_by(|&a, &b| (stops[left[a]].grasp_mm - at).norm().total_cmp(&(stops[left[b]].grasp_mm - at).norm()))
    {
        let i = left.swap_remove(k);
        at = stops[i].drop_mm;
        order.push(i);
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stop(grasp: [f64; 3], drop: [f64; 3]) -> Stop {
        Stop { grasp_mm: grasp.into(), drop_mm: drop.into() }
    }

    /// Every order of `n` things (Heap's algorithm).
    fn permutations(n: usize) -> Vec<Vec<usize>> {
        fn heap(k: usize, a: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
            if k <= 1 {
                out.push(a.clone());
                return;
            }
            for i in 0..k {
                heap(k - 1, a, out);
                let j = if k % 2 == 0 { i } else { 0 };
                a.swap(j, k - 1);
            }
        }
        let mut out = Vec::new();
        heap(n, &mut (0..n).collect(), &mut out);
        out
    }

    /// A board's worth of objects in a fixed pseudo-random spread, with the four bins of the default config.
    fn board(n: usize, seed: u64) -> Vec<Stop> {
        let bins = [[0.0, 200.0, 40.0], [0.0, -200.0, 40.0], [-120.0, 160.0, 40.0], [-120.0, -160.0, 40.0]];
        let mut s = seed;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 33) as f64 / (1u64 << 31) as f64
        };
        (0..n)
            .map(|_| stop([88.0 + 125.0 * next(), -108.0 + 275.0 * next(), 10.0], bins[(next() * 4.0) as usize]))
            .collect()
    }

    #[test]
    fn the_exact_order_is_the_least_travel_of_all_orders() {
        let hand = Point3::new(0.0, 200.0, 40.0);
        for seed in 1..6 {
            let stops = board(7, seed);
            let order = least_travel(&hand, &stops);
            let mut sorted = order.clone();
            sorted.sort_unstable();
            assert_eq!(sorted, (0..7).collect::<Vec<_>>(), "every object once");
            let brute = permutations(7).iter().map(|p| travel_mm(&hand, &stops, p)).fold(f64::INFINITY, f64::min);
            let found = travel_mm(&hand, &stops, &order);
            assert!((found - brute).abs() < 1e-9, "seed {seed}: {found} vs the best of all orders {brute}");
        }
    }

    #[test]
    fn it_beats_colour_by_colour_and_nearest_next_on_a_spread_board() {
        let hand = Point3::new(0.0, 0.0, 200.0);
        let stops = board(10, 42);
        let least = travel_mm(&hand, &stops, &least_travel(&hand, &stops));
        let greedy = travel_mm(&hand, &stops, &nearest_next(&hand, &stops));
        assert!(least <= greedy + 1e-9, "{least} vs {greedy}");
        // Colour by colour (the bins in turn) travels farther.
        let mut by_bin: Vec<usize> = (0..stops.len()).collect();
        by_bin.sort_by(|&a, &b| stops[a].drop_mm.y.total_cmp(&stops[b].drop_mm.y));
        assert!(least < travel_mm(&hand, &stops, &by_bin), "{least}");
    }

    #[test]
    fn beyond_the_exact_size_every_object_is_still_picked_once() {
        let stops = board(EXACT_MAX + 3, 9);
        let mut order = least_travel(&Point3::origin(), &stops);
        order.sort_unstable();
        assert_eq!(order, (0..stops.len()).collect::<Vec<_>>());
        assert!(least_travel(&Point3::origin(), &[]).is_empty());
    }
}
