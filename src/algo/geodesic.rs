//! Geodesic distances on a triangle mesh by fast marching (Kimmel & Sethian, "Computing geodesic
//! paths on manifolds", PNAS 95(15), 1998).
//!
//! Vertices are accepted in order of distance from a heap. A vertex C of a triangle (A, B, C)
//! whose other two vertices have distances is updated through edge AB from the *virtual point
//! source* those distances imply (Novotni & Klein, "Computing geodesic distances on triangular
//! meshes", WSCG 2002): in the triangle's plane, the point S on the far side of AB with
//! |SA| = T_A and |SB| = T_B; T_C = |SC| when the straight path S → C crosses AB, otherwise C
//! takes the better of the two edge paths. Kimmel & Sethian's update assumes a planar wavefront
//! instead, which overestimates every distance by a first-order amount that depends on the
//! mesh's directions (1.5% on a flat grid, 0.7% on a cylinder); the point-source update is exact
//! on flat and developable meshes (cylinder, cone) and second-order on curved ones. Where T_A and
//! T_B imply no source (|T_A − T_B| ≥ |AB|, from accumulated error), the planar update is the
//! fallback. An obtuse angle at C breaks causality, so — as Kimmel & Sethian prescribe — the
//! triangle across AB is unfolded into C's plane, and on from there, until a vertex D falls inside
//! the acute wedge at C; the update then uses the two virtual triangles (A, D, C) and (D, B, C).

use super::mesh::TriMesh;
use nalgebra::{Vector2, Vector3};
use std::cmp::Ordering;

/// How many triangles the obtuse-angle unfolding may cross.
const MAX_UNFOLD: usize = 8;
/// Edge rings around a source initialised with straight-line distances.
const SOURCE_RINGS: usize = 3;

/// The march's front: the vertices with a tentative distance, in a binary heap keyed by
/// (distance, vertex) — the total order that decides every tie the same way — where each vertex
/// is held once and its key lowered in place ([`Front::set`]). The vertices leave in the order a
/// heap holding every pushed (distance, vertex) pair would give them once its stale pairs were
/// skipped, without those pairs.
struct Front {
    items: Vec<(f64, u32)>,
    /// Each vertex's index in `items`, or [`NOT_HELD`].
    pos: Vec<u32>,
}

const NOT_HELD: u32 = u32::MAX;

impl Front {
    fn new(n: usize) -> Front {
        Front {
            items: Vec::new(),
            pos: vec![NOT_HELD; n],
        }
    }

    fn clear(&mut self) {
        for &(_, v) in &self.items {
            self.pos[v as usize] = NOT_HELD;
        }
        self.items.clear();
    }

    fn before(a: (f64, u32), b: (f64, u32)) -> bool {
        a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)) == Ordering::Less
    }

    /// Holds `v` at distance `d`: added, or moved up if held (`d` is never larger than its key:
    /// a vertex's distance only falls).
    fn set(&mut self, d: f64, v: u32) {
        let i = match self.pos[v as usize] {
            NOT_HELD => {
                self.items.push((d, v));
                self.items.len() - 1
            }
            i => {
                self.items[i as usize].0 = d;
                i as usize
            }
        };
        self.up(i);
    }

    /// The vertex of least (distance, vertex), taken out.
    fn pop(&mut self) -> Option<u32> {
        let top = *self.items.first()?;
        let last = self.items.pop().expect("not empty");
        self.pos[top.1 as usize] = NOT_HELD;
        if !self.items.is_empty() {
            self.put(0, last);
            self.down(0);
        }
        Some(top.1)
    }

    fn up(&mut self, mut i: usize) {
        let it = self.items[i];
        while i > 0 {
            let parent = (i - 1) / 2;
            if !Self::before(it, self.items[parent]) {
                break;
            }
            self.put(i, self.items[parent]);
            i = parent;
        }
        self.put(i, it);
    }

    fn down(&mut self, mut i: usize) {
        let n = self.items.len();
        let it = self.items[i];
        loop {
            let l = 2 * i + 1;
            if l >= n {
                break;
            }
            let c = if l + 1 < n && Self::before(self.items[l + 1], self.items[l]) {
                l + 1
            } else {
                l
            };
            if !Self::before(self.items[c], it) {
                break;
            }
            self.put(i, self.items[c]);
            i = c;
        }
        self.put(i, it);
    }

    /// `it` into slot `i`, its vertex's position kept with it.
    fn put(&mut self, i: usize, it: (f64, u32)) {
        self.items[i] = it;
        self.pos[it.1 as usize] = i as u32;
    }
}

/// What a march needs from one mesh, computed once and shared by its marches.
///
/// Per triangle corner C (of triangle t, at index k: entry 3t + k), what an update of C through
/// the opposite edge needs from the geometry: the other two vertices A, B (in [`others`]' order)
/// in C's 2D frame (C at the origin, A on +x), the edge lengths |CA|, |CB| and what the point
/// source through AB needs of AB alone ([`segment`]); whether a repeated update there may be
/// skipped; and the triangle across that edge. The same expressions as computing them in each
/// update, so the distances are the same bit for bit; a degenerate triangle has NaN
/// coordinates. The triangles around each vertex are kept in one array (in the mesh's order), so
/// a march reads its neighbourhood from contiguous memory instead of a list per vertex, and an
/// obtuse corner's unfolding looks up the next triangle here instead of hashing its edge.
#[derive(Clone, Debug)]
pub struct Corners {
    geo: Vec<[f64; 10]>,
    /// Neither obtuse nor in a triangle with a repeated vertex: where a march may skip a
    /// repeated update ([`FastMarching::last`]).
    skippable: Vec<bool>,
    /// The triangle across the edge opposite each corner ([`TriMesh::across`]), `u32::MAX` for none.
    across: Vec<u32>,
    /// Triangles of vertex v: `vert_tris[vert_start[v]..vert_start[v + 1]]`.
    vert_start: Vec<u32>,
    vert_tris: Vec<u32>,
}

const NO_TRIANGLE: u32 = u32::MAX;

impl Corners {
    pub fn new(mesh: &TriMesh) -> Corners {
        use rayon::prelude::*;
        let geo: Vec<[f64; 10]> = (0..mesh.tris.len() * 3)
            .into_par_iter()
            .map(|i| {
                let tri = mesh.tris[i / 3];
                let c = tri[i % 3];
                let (a, b) = others(tri, c);
                let (pc, pa, pb) = (mesh.vertex(c), mesh.vertex(a), mesh.vertex(b));
                let (la, lb) = ((pa - pc).norm(), (pb - pc).norm());
                let ex = (pa - pc).normalize();
                let nrm = (pa - pc).cross(&(pb - pc));
                let nan = f64::NAN;
                if nrm.norm() < 1e-300 {
                    return [nan, nan, nan, nan, la, lb, nan, nan, nan, nan];
                }
                let ey = nrm.normalize().cross(&ex);
                let to2 = |p: &Vector3<f64>| Vector2::new((p - pc).dot(&ex), (p - pc).dot(&ey));
                let (qa, qb) = (to2(&pa), to2(&pb));
                let [l, ux, uy, side] = segment(qa, qb).unwrap_or([nan; 4]);
                [qa.x, qa.y, qb.x, qb.y, la, lb, l, ux, uy, side]
            })
            .collect();
        let obtuse: Vec<bool> = geo
            .iter()
            .map(|q| q[0] * q[2] + q[1] * q[3] < 0.0)
            .collect();
        let mut vert_start = Vec::with_capacity(mesh.verts.len() + 1);
        let mut vert_tris = Vec::with_capacity(mesh.tris.len() * 3);
        vert_start.push(0);
        for ts in &mesh.vert_tris {
            vert_tris.extend_from_slice(ts);
            vert_start.push(vert_tris.len() as u32);
        }
        let skippable = obtuse
            .iter()
            .enumerate()
            .map(|(i, &o)| {
                let t = mesh.tris[i / 3];
                !o && t[0] != t[1] && t[1] != t[2] && t[0] != t[2]
            })
            .collect();
        let mut corners = Corners {
            geo,
            skippable,
            across: Vec::new(),
            vert_start,
            vert_tris,
        };
        corners.across = (0..mesh.tris.len() * 3)
            .into_par_iter()
            .map(|i| {
                let (t, tri) = ((i / 3) as u32, mesh.tris[i / 3]);
                let (a, b) = others(tri, tri[i % 3]);
                // The one other triangle with both ends of the edge; where the edge has none
                // or several (a border, a non-manifold edge), the mesh's own answer.
                let mut with_edge = corners
                    .tris_of(a)
                    .iter()
                    .filter(|&&u| u != t && mesh.tris[u as usize].contains(&b));
                match (with_edge.next(), with_edge.next()) {
                    (Some(&u), None)
                        if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] =>
                    {
                        u
                    }
                    _ => mesh.across(a, b, t).unwrap_or(NO_TRIANGLE),
                }
            })
            .collect();
        corners
    }

    /// The triangles around vertex `v`, in the mesh's order.
    fn tris_of(&self, v: u32) -> &[u32] {
        let v = v as usize;
        &self.vert_tris[self.vert_start[v] as usize..self.vert_start[v + 1] as usize]
    }

    /// [`TriMesh::across`] from the table: the triangle across edge (e0, e1) of triangle `t`.
    fn across(&self, mesh: &TriMesh, e0: u32, e1: u32, t: u32) -> Option<u32> {
        let tri = mesh.tris[t as usize];
        let edge = (e0.min(e1), e0.max(e1));
        if let Some(k) = (0..3).find(|&k| tri[k] != e0 && tri[k] != e1) {
            let (a, b) = others(tri, tri[k]);
            if (a.min(b), a.max(b)) == edge {
                let x = self.across[t as usize * 3 + k];
                return (x != NO_TRIANGLE).then_some(x);
            }
        }
        // A triangle with a repeated vertex: what the table was not built for.
        mesh.across(e0, e1, t)
    }
}

/// A reusable solver for repeated distance queries on one mesh.
pub struct FastMarching<'m> {
    mesh: &'m TriMesh,
    corners: std::borrow::Cow<'m, Corners>,
    dist: Vec<f64>,
    accepted: Vec<bool>,
    heap: Front,
    /// Per triangle corner (as in [`Corners`]), what its first update read of the vertex that
    /// was not yet accepted. A corner C of triangle (A, B, C) is updated when A is accepted and
    /// when B is; by the second, A's distance is final, so the second update has the first's
    /// inputs exactly when B's distance is what the first read — and the same inputs give the
    /// same arrival time, which cannot improve on what the first set (a vertex's distance only
    /// falls), so that update is skipped. Not at an obtuse corner, whose unfolding reads a third
    /// vertex, nor in a triangle with a repeated vertex ([`Corners::skippable`]). Bit for bit
    /// the march without the skip (unit test); a quarter of the candidate updates on the
    /// default finger's mesh (17k of 68k a march).
    last: Vec<f64>,
    /// Off: every update is computed (the reference for the test).
    skip_repeats: bool,
}

impl<'m> FastMarching<'m> {
    pub fn new(mesh: &'m TriMesh) -> FastMarching<'m> {
        Self::with(mesh, std::borrow::Cow::Owned(Corners::new(mesh)))
    }

    /// A solver using `corners` (of this `mesh`), shared by the solvers of one mesh.
    pub fn sharing(mesh: &'m TriMesh, corners: &'m Corners) -> FastMarching<'m> {
        Self::with(mesh, std::borrow::Cow::Borrowed(corners))
    }

    fn with(mesh: &'m TriMesh, corners: std::borrow::Cow<'m, Corners>) -> FastMarching<'m> {
        FastMarching {
            mesh,
            corners,
            dist: vec![f64::INFINITY; mesh.verts.len()],
            accepted: vec![false; mesh.verts.len()],
            heap: Front::new(mesh.verts.len()),
            last: vec![f64::NAN; mesh.tris.len() * 3],
            skip_repeats: true,
        }
    }

    /// Distances (mm) from the nearest of `sources` to every vertex (∞ where unreachable).
    pub fn distances(&mut self, sources: &[u32]) -> &[f64] {
        self.reset();
        for &s in sources {
            self.seed(&self.mesh.vertex(s), s);
        }
        self.march();
        &self.dist
    }

    /// Distances from an arbitrary surface point `p` lying in or next to the triangles around
    /// `seeds`.
    pub fn distances_from_point(&mut self, p: &Vector3<f64>, seeds: &[u32]) -> &[f64] {
        self.reset();
        for &s in seeds {
            self.seed(p, s);
        }
        self.march();
        &self.dist
    }

    fn reset(&mut self) {
        self.dist.iter_mut().for_each(|d| *d = f64::INFINITY);
        self.accepted.iter_mut().for_each(|a| *a = false);
        self.last.iter_mut().for_each(|l| *l = f64::NAN);
        self.heap.clear();
    }

    /// Starts the front at source point `p` near vertex `s`. A point source's first-order error
    /// is largest next to it, where the wavefront is most curved, so the first rings around `s`
    /// get their straight-line distance to `p` instead (the surface is flat to within
    /// (ring radius)²·κ/2 there).
    fn seed(&mut self, p: &Vector3<f64>, s: u32) {
        for v in self.rings(s, SOURCE_RINGS) {
            let d = (self.mesh.vertex(v) - p).norm();
            if d < self.dist[v as usize] {
                self.dist[v as usize] = d;
                self.heap.set(d, v);
            }
        }
    }

    fn march(&mut self) {
        while let Some(v) = self.heap.pop() {
            self.accepted[v as usize] = true;
            let tris = self.corners.tris_of(v);
            // A march is bound by the latency of its loads: every triangle's data is met in the
            // order the front reaches it, which no hardware prefetcher predicts. So all of this
            // vertex's triangles are asked for first, and their misses overlap instead of each
            // update waiting on its own (a hint: no result depends on it).
            for &t in tris {
                let t = t as usize;
                prefetch(&self.mesh.tris[t]);
                let g = self.corners.geo[t * 3..t * 3 + 3].as_ptr() as *const u8;
                for line in 0..4 {
                    prefetch(g.wrapping_add(64 * line));
                }
                prefetch(&self.last[t * 3]);
            }
            for &t in tris {
                let tri = self.mesh.tris[t as usize];
                for (k, &c) in tri.iter().enumerate() {
                    if self.accepted[c as usize] {
                        continue;
                    }
                    let (a, b) = others(tri, c);
                    let slot = t as usize * 3 + k;
                    if self.skip_repeats && self.corners.skippable[slot] {
                        if self.last[slot] == self.dist[v as usize] {
                            continue;
                        }
                        let other = if a == v { b } else { a };
                        self.last[slot] = self.dist[other as usize];
                    }
                    let new = self.update(c, a, b, t, k);
                    if new < self.dist[c as usize] {
                        self.dist[c as usize] = new;
                        self.heap.set(new, c);
                    }
                }
            }
        }
    }

    /// Vertices within `k` edge rings of `s` (including `s`).
    fn rings(&self, s: u32, k: usize) -> Vec<u32> {
        let mut out = vec![s];
        let mut frontier = vec![s];
        for _ in 0..k {
            let mut next = Vec::new();
            for &v in &frontier {
                for &t in &self.mesh.vert_tris[v as usize] {
                    for &w in &self.mesh.tris[t as usize] {
                        if !out.contains(&w) {
                            out.push(w);
                            next.push(w);
                        }
                    }
                }
            }
            frontier = next;
        }
        out
    }

    /// Best arrival time at C (corner k) through triangle t = (A, B, C).
    fn update(&self, c: u32, a: u32, b: u32, t: u32, k: usize) -> f64 {
        let (ta, tb) = (self.dist[a as usize], self.dist[b as usize]);
        let q = &self.corners.geo[t as usize * 3 + k];
        let mut best = (ta + q[4]).min(tb + q[5]);
        if !(ta.is_finite() && tb.is_finite()) || q[0].is_nan() {
            return best;
        }
        let (qa, qb) = (Vector2::new(q[0], q[1]), Vector2::new(q[2], q[3]));
        if qa.dot(&qb) >= 0.0 {
            let seg = [q[6], q[7], q[8], q[9]];
            let seg = (!seg[0].is_nan()).then_some(seg);
            best = best.min(wave_on(qa, ta, qb, tb, seg));
        } else if let Some((qd, td)) = self.unfold(c, a, b, t, qa, qb) {
            best = best.min(wave(qa, ta, qd, td)).min(wave(qd, td, qb, tb));
        }
        best
    }

    /// The update as first written, from the 3D geometry each time (what [`Corners`] must
    /// reproduce bit for bit).
    #[cfg(test)]
    fn update_reference(&self, c: u32, a: u32, b: u32, t: u32) -> f64 {
        let (ta, tb) = (self.dist[a as usize], self.dist[b as usize]);
        let m = self.mesh;
        let (pc, pa, pb) = (m.vertex(c), m.vertex(a), m.vertex(b));
        let mut best = (ta + (pa - pc).norm()).min(tb + (pb - pc).norm());
        if !(ta.is_finite() && tb.is_finite()) {
            return best;
        }
        let ex = (pa - pc).normalize();
        let nrm = (pa - pc).cross(&(pb - pc));
        if nrm.norm() < 1e-300 {
            return best;
        }
        let ey = nrm.normalize().cross(&ex);
        let to2 = |p: &Vector3<f64>| Vector2::new((p - pc).dot(&ex), (p - pc).dot(&ey));
        let (qa, qb) = (to2(&pa), to2(&pb));
        if qa.dot(&qb) >= 0.0 {
            best = best.min(wave(qa, ta, qb, tb));
        } else if let Some((qd, td)) = self.unfold(c, a, b, t, qa, qb) {
            best = best.min(wave(qa, ta, qd, td)).min(wave(qd, td, qb, tb));
        }
        best
    }

    /// Unfolds the strip of triangles across AB (and beyond) into C's plane until a vertex with a
    /// distance lands inside the acute wedge at C; returns its 2D position and distance.
    fn unfold(
        &self,
        c: u32,
        a: u32,
        b: u32,
        t: u32,
        qa: Vector2<f64>,
        qb: Vector2<f64>,
    ) -> Option<(Vector2<f64>, f64)> {
        let m = self.mesh;
        // The acute wedge at C: directions making ≤ 90° with both CA and CB.
        let in_wedge = |q: Vector2<f64>| q.dot(&qa) >= 0.0 && q.dot(&qb) >= 0.0;
        let (mut e0, mut e1, mut q0, mut q1, mut tri) = (a, b, qa, qb, t);
        for _ in 0..MAX_UNFOLD {
            let next = self.corners.across(m, e0, e1, tri)?;
            let d = m.third(next, e0, e1);
            if d == c {
                return None;
            }
            // Place D in the plane: same distances to e0 and e1 as in 3D, on the far side of the
            // edge from C (the origin).
            let (p0, p1, pd) = (m.vertex(e0), m.vertex(e1), m.vertex(d));
            let (r0, r1) = ((pd - p0).norm(), (pd - p1).norm());
            let qd = place(q0, q1, r0, r1)?;
            let td = self.dist[d as usize];
            if in_wedge(qd) {
                return td.is_finite().then_some((qd, td));
            }
            // Continue across the edge of the new triangle that the wedge still crosses.
            let cross = |u: Vector2<f64>, v: Vector2<f64>| u.x * v.y - u.y * v.x;
            let wedge_mid = qa.normalize() + qb.normalize();
            if cross(qd, wedge_mid) * cross(q0, wedge_mid) < 0.0 {
                (e1, q1) = (d, qd);
            } else {
                (e0, q0) = (d, qd);
            }
            tri = next;
        }
        None
    }
}

/// Asks for the cache line holding `p` (no effect off x86-64, and never a fault: a prefetch
/// of any address is only a hint).
#[inline(always)]
fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `prefetcht0` reads nothing architecturally and cannot fault, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p as *const i8)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// The other two vertices of a triangle.
fn others(tri: [u32; 3], c: u32) -> (u32, u32) {
    match tri.iter().position(|&v| v == c) {
        Some(0) => (tri[1], tri[2]),
        Some(1) => (tri[2], tri[0]),
        _ => (tri[0], tri[1]),
    }
}

/// The point at distances r0 from q0 and r1 from q1, on the side of the line q0–q1 away from the
/// origin.
fn place(q0: Vector2<f64>, q1: Vector2<f64>, r0: f64, r1: f64) -> Option<Vector2<f64>> {
    Some(place_on(q0, &segment(q0, q1)?, r0, r1))
}

/// What [`place`] needs of the segment q0–q1 alone: its length l, unit direction u and the side
/// (±1 along u's left normal) away from the origin; None when it has no length.
fn segment(q0: Vector2<f64>, q1: Vector2<f64>) -> Option<[f64; 4]> {
    let e = q1 - q0;
    let l = e.norm();
    if l < 1e-300 {
        return None;
    }
    let u = e / l;
    let perp = Vector2::new(-u.y, u.x);
    // Choose the side opposite the origin.
    let side = if perp.dot(&(-q0)) > 0.0 { -1.0 } else { 1.0 };
    Some([l, u.x, u.y, side])
}

/// [`place`] with the segment's part ([`segment`]) given.
fn place_on(q0: Vector2<f64>, seg: &[f64; 4], r0: f64, r1: f64) -> Vector2<f64> {
    let [l, ux, uy, side] = *seg;
    let u = Vector2::new(ux, uy);
    let x = (r0 * r0 - r1 * r1 + l * l) / (2.0 * l);
    let h = (r0 * r0 - x * x).max(0.0).sqrt();
    let perp = Vector2::new(-u.y, u.x);
    let base = q0 + u * x;
    base + perp * (side * h)
}

/// Arrival time at the origin through the segment (qa, qb) with times ta, tb there: from the
/// virtual point source both times imply, or — where they imply none (|ta − tb| beyond the
/// segment's length, from accumulated error) — from a planar wave.
fn wave(qa: Vector2<f64>, ta: f64, qb: Vector2<f64>, tb: f64) -> f64 {
    wave_on(qa, ta, qb, tb, segment(qa, qb))
}

/// [`wave`] with the segment's part of the point source ([`segment`]) given.
fn wave_on(qa: Vector2<f64>, ta: f64, qb: Vector2<f64>, tb: f64, seg: Option<[f64; 4]>) -> f64 {
    point_source_on(qa, ta, qb, tb, seg).unwrap_or_else(|| planar(qa, ta, qb, tb))
}

/// The distance from the virtual source S (|S − qa| = ta, |S − qb| = tb, on the far side of the
/// segment from the origin) to the origin, if the straight path from S crosses the segment;
/// `Some(∞)` if it passes outside it, `None` if no such S exists.
fn point_source_on(
    qa: Vector2<f64>,
    ta: f64,
    qb: Vector2<f64>,
    tb: f64,
    seg: Option<[f64; 4]>,
) -> Option<f64> {
    // A segment without length implies no source.
    let seg = seg?;
    let l = seg[0];
    if (ta - tb).abs() >= l * (1.0 - 1e-12) {
        return None;
    }
    let s = place_on(qa, &seg, ta, tb);
    let cross = |u: Vector2<f64>, v: Vector2<f64>| u.x * v.y - u.y * v.x;
    // The ray S → origin crosses segment AB iff A and B lie on opposite sides of it.
    let (ca, cb) = (cross(-s, qa - s), cross(-s, qb - s));
    if ca * cb > 0.0 {
        return Some(f64::INFINITY);
    }
    Some(s.norm())
}

/// Planar-wave value at the origin from (qa, ta), (qb, tb); ∞ when the wave does not arrive
/// through the segment between them.
fn planar(qa: Vector2<f64>, ta: f64, qb: Vector2<f64>, tb: f64) -> f64 {
    let det = qa.x * qb.y - qa.y * qb.x;
    if det.abs() < 1e-300 {
        return f64::INFINITY;
    }
    // P n = (T − T₀·1) with P = [qaᵀ; qbᵀ]; n = u − T₀ v.
    let inv = |r: Vector2<f64>| {
        Vector2::new(
            (qb.y * r.x - qa.y * r.y) / det,
            (-qb.x * r.x + qa.x * r.y) / det,
        )
    };
    let u = inv(Vector2::new(ta, tb));
    let v = inv(Vector2::new(1.0, 1.0));
    let (aa, bb, cc) = (v.dot(&v), -2.0 * u.dot(&v), u.dot(&u) - 1.0);
    let disc = bb * bb - 4.0 * aa * cc;
    if disc < 0.0 || aa < 1e-300 {
        return f64::INFINITY;
    }
    let t0 = (-bb + disc.sqrt()) / (2.0 * aa);
    if t0 < ta.max(tb) {
        return f64::INFINITY;
    }
    let n = u - v * t0;
    // The characteristic arrives from −n: it must lie in the cone spanned by qa and qb.
    let (alpha, beta) = {
        let r = -n;
        (
            (qb.y * r.x - qb.x * r.y) / det,
            (-qa.y * r.x + qa.x * r.y) / det,
        )
    };
    if alpha >= -1e-12 && beta >= -1e-12 {
        t0
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, h: f64, f: impl Fn(f64, f64) -> [f64; 3]) -> TriMesh {
        let verts = (0..n * n)
            .map(|k| f((k % n) as f64 * h, (k / n) as f64 * h))
            .collect();
        TriMesh::grid(n, n, verts)
    }

    /// The tabulated corner geometry gives every update the same value, bit for bit, as
    /// computing it from the 3D vertices (a sheared, curved grid, so obtuse corners unfold).
    #[test]
    fn tabulated_updates_equal_the_geometric_ones_bit_for_bit() {
        let m = grid(41, 0.25, |x, y| {
            let (u, v) = (x + 0.6 * y, y);
            [u, v, 0.02 * (u * u + 0.5 * v * v)]
        });
        let mut fm = FastMarching::new(&m);
        fm.distances(&[20 * 41 + 20]);
        let (mut checked, mut unfolded) = (0, 0);
        for (t, tri) in m.tris.iter().enumerate() {
            for (k, &c) in tri.iter().enumerate() {
                let (a, b) = others(*tri, c);
                let fast = fm.update(c, a, b, t as u32, k);
                let slow = fm.update_reference(c, a, b, t as u32);
                assert_eq!(fast.to_bits(), slow.to_bits(), "triangle {t} corner {k}");
                checked += 1;
                let q = &fm.corners.geo[t * 3 + k];
                let obtuse = q[0] * q[2] + q[1] * q[3] < 0.0;
                assert_eq!(fm.corners.skippable[t * 3 + k], !obtuse);
                let (a, b) = others(*tri, c);
                assert_eq!(
                    fm.corners.across(&m, a, b, t as u32),
                    m.across(a, b, t as u32)
                );
                assert_eq!(fm.corners.tris_of(c), &m.vert_tris[c as usize][..]);
                if obtuse {
                    unfolded += 1;
                }
            }
        }
        assert!(
            checked > 9000 && unfolded > 100,
            "{checked} corners, {unfolded} obtuse"
        );
    }

    /// Skipping the updates whose inputs repeat changes no distance, not even in the last bit
    /// (the sheared, curved grid with obtuse corners; sources inside, on the edge, several).
    #[test]
    fn skipping_repeated_updates_changes_nothing() {
        let m = grid(41, 0.25, |x, y| {
            let (u, v) = (x + 0.6 * y, y);
            [u, v, 0.02 * (u * u + 0.5 * v * v)]
        });
        let (mut fast, mut slow) = (FastMarching::new(&m), FastMarching::new(&m));
        slow.skip_repeats = false;
        for sources in [vec![20 * 41 + 20], vec![0], vec![5, 41 * 40 + 3, 900]] {
            let (a, b) = (fast.distances(&sources).to_vec(), slow.distances(&sources));
            assert!(
                a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "sources {sources:?}"
            );
        }
    }

    #[test]
    fn flat_mesh_gives_euclidean_distances() {
        let n = 61;
        let h = 0.2;
        let m = grid(n, h, |x, y| [x, y, 0.0]);
        let mut fm = FastMarching::new(&m);
        let src = (30 * n + 30) as u32;
        let d = fm.distances(&[src]).to_vec();
        let mut worst = 0f64;
        for (k, dk) in d.iter().enumerate() {
            let (x, y) = ((k % n) as f64 * h - 6.0, (k / n) as f64 * h - 6.0);
            let e = (x * x + y * y).sqrt();
            if e > 1.0 {
                worst = worst.max((dk - e).abs() / e);
            }
        }
        // Exact on a flat mesh (the planar-wavefront update was off by up to 1.5% here).
        assert!(worst < 1e-9, "worst relative error {worst}");
        let far = d[n - 1]; // corner (6, −6) from the centre
        assert!((far - 72f64.sqrt()).abs() / 72f64.sqrt() < 1e-9, "{far}");
    }

    /// A cylinder of radius r, unrolled, is flat: geodesics are straight lines in (r·θ, y).
    #[test]
    fn cylinder_geodesics_match_the_unrolled_plane() {
        let (r, n) = (7.0, 81);
        let m = grid(n, 1.0, |i, j| {
            let th = (i - 40.0) * 0.02;
            [r * th.sin(), (j - 40.0) * 0.14, r * th.cos()]
        });
        let mut fm = FastMarching::new(&m);
        let d = fm.distances(&[(40 * n + 40) as u32]).to_vec();
        for &(i, j) in &[(80usize, 40usize), (80, 80), (60, 0), (10, 70)] {
            let s = (i as f64 - 40.0) * 0.02 * r;
            let y = (j as f64 - 40.0) * 0.14;
            let exact = (s * s + y * y).sqrt();
            let got = d[j * n + i];
            // What remains is the mesh's own: its edges are chords, 2.7e-5 shorter than the
            // arcs at this spacing (the planar-wavefront update was off by 0.7% at (60, 0)).
            assert!(
                (got - exact).abs() / exact < 1e-4,
                "({i},{j}): {got} vs {exact}"
            );
        }
    }

    /// The front gives up its vertices in (distance, vertex) order, ties by vertex, whatever
    /// order they were set and lowered in — the order of a heap of every pushed pair with the
    /// stale pairs skipped.
    #[test]
    fn front_pops_in_distance_then_vertex_order() {
        let mut rnd = crate::algo::test_shapes::uniform(0x5851_f42d_4c95_7f2d);
        let n = 500;
        let mut front = Front::new(n);
        for round in 0..3 {
            let mut key = vec![f64::INFINITY; n];
            for _ in 0..2000 {
                let v = (rnd() * n as f64) as usize % n;
                // Coarse keys, so that ties between vertices happen.
                let d = (rnd() * 40.0).floor();
                if d < key[v] {
                    key[v] = d;
                    front.set(d, v as u32);
                }
            }
            let mut want: Vec<(f64, u32)> = (0..n)
                .filter(|&v| key[v].is_finite())
                .map(|v| (key[v], v as u32))
                .collect();
            want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let got: Vec<u32> = std::iter::from_fn(|| front.pop()).collect();
            assert_eq!(
                got,
                want.iter().map(|w| w.1).collect::<Vec<_>>(),
                "round {round}"
            );
            front.clear();
        }
    }

    /// A fingertip-sized march for timing (not a timed test; run by hand): `cargo test --release
    /// --lib geodesic::tests::march_timing -- --ignored --nocapture`. A 108 × 108 grid over a
    /// curved, skewed cap (about the unwrap's 11.6k vertices, obtuse corners included), 24
    /// marches from spread sources on one thread; prints the best of 15 and a checksum.
    #[test]
    #[ignore]
    fn march_timing() {
        let n = 108;
        let m = grid(n, 1.0, |i, j| {
            let (x, y) = ((i - 54.0) * 0.18 + 0.03 * j, (j - 54.0) * 0.18);
            [x, y, -0.05 * x * x - 0.02 * y * y]
        });
        let sources: Vec<u32> = (0..24)
            .map(|k| ((10 + (k * 37) % 88) * n + 10 + (k * 53) % 88) as u32)
            .collect();
        let corners = Corners::new(&m);
        // The thread's CPU time as well as the wall's: on a shared host the wall includes the
        // time the hypervisor ran someone else.
        let cpu = || {
            let mut t = libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            };
            // SAFETY: a valid pointer to a timespec, which the call fills.
            unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
            t.tv_sec as f64 * 1e3 + t.tv_nsec as f64 * 1e-6
        };
        let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
        let mut sum = 0.0;
        for _ in 0..15 {
            let (t, c) = (std::time::Instant::now(), cpu());
            sum = 0.0;
            for &s in &sources {
                let mut fm = FastMarching::sharing(&m, &corners);
                sum += fm.distances(&[s]).iter().sum::<f64>();
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            best_cpu = best_cpu.min(cpu() - c);
        }
        println!(
            "24 marches over {} vertices: best {best:.2} ms wall, {best_cpu:.2} ms CPU, \
             checksum {sum:.12e}",
            n * n
        );
    }

    /// On a sphere, distances are great-circle arcs; a skewed latitude–longitude mesh has many
    /// obtuse triangles, which the unfolding must handle.
    #[test]
    fn sphere_geodesics_are_great_circles() {
        let r = 8.0;
        let n = 121;
        let m = grid(n, 1.0, |i, j| {
            let lon = (i - 60.0) * 0.02 + 0.004 * j; // skewed: obtuse triangles
            let lat = (j - 60.0) * 0.02;
            [
                r * lat.cos() * lon.sin(),
                r * lat.sin(),
                r * lat.cos() * lon.cos(),
            ]
        });
        let src = (60 * n + 60) as u32;
        let ps = m.vertex(src) / r;
        let mut fm = FastMarching::new(&m);
        let d = fm.distances(&[src]).to_vec();
        let mut worst = 0f64;
        for k in (0..n * n).step_by(37) {
            let pk = m.vertex(k as u32) / r;
            let exact = r * ps.dot(&pk).clamp(-1.0, 1.0).acos();
            if exact > 2.0 {
                worst = worst.max((d[k] - exact).abs() / exact);
            }
        }
        // Measured 0.52% (1.26% with the planar-wavefront update): on a curved surface the
        // virtual sources of neighbouring vertices disagree at second order.
        assert!(worst < 0.007, "worst relative error {worst}");
    }
}
