//! A triangle mesh with the adjacency the geodesic solver needs.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// The edge map's hasher: the two vertex indices folded in by one multiply each (the Fx hash of
/// rustc), several times faster than the standard library's SipHash, whose protection against
/// chosen keys an edge map does not need (its keys are indices this program assigned). Only
/// lookups and a sorted listing read the map, so no result depends on the hash.
#[derive(Clone, Copy, Default)]
struct EdgeHasher(u64);

impl Hasher for EdgeHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.add(b as u64);
        }
    }
    fn write_u32(&mut self, i: u32) {
        self.add(i as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

impl EdgeHasher {
    fn add(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
}

type EdgeMap = HashMap<(u32, u32), [u32; 2], BuildHasherDefault<EdgeHasher>>;

/// An indexed triangle mesh (mm) with vertex → triangles and edge → triangles adjacency.
#[derive(Clone, Debug)]
pub struct TriMesh {
    pub verts: Vec<[f64; 3]>,
    pub tris: Vec<[u32; 3]>,
    /// Triangles around each vertex.
    pub vert_tris: Vec<Vec<u32>>,
    /// The (at most two) triangles on each edge, keyed by (min, max) vertex.
    edge_tris: EdgeMap,
}

const NONE: u32 = u32::MAX;

impl TriMesh {
    pub fn new(verts: Vec<[f64; 3]>, tris: Vec<[u32; 3]>) -> TriMesh {
        let mut vert_tris = vec![Vec::new(); verts.len()];
        let mut edge_tris =
            EdgeMap::with_capacity_and_hasher(tris.len() * 2, BuildHasherDefault::default());
        for (t, tri) in tris.iter().enumerate() {
            for k in 0..3 {
                vert_tris[tri[k] as usize].push(t as u32);
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let e = edge_tris
                    .entry((a.min(b), a.max(b)))
                    .or_insert([NONE, NONE]);
                if e[0] == NONE {
                    e[0] = t as u32;
                } else {
                    e[1] = t as u32;
                }
            }
        }
        TriMesh {
            verts,
            tris,
            vert_tris,
            edge_tris,
        }
    }

    /// The triangle across edge (a, b) from triangle `t`, if any.
    pub fn across(&self, a: u32, b: u32, t: u32) -> Option<u32> {
        let e = self.edge_tris.get(&(a.min(b), a.max(b)))?;
        let other = if e[0] == t { e[1] } else { e[0] };
        (other != NONE && other != t).then_some(other)
    }

    /// Vertices on the mesh's boundary (on an edge with one triangle), sorted.
    pub fn boundary_vertices(&self) -> Vec<u32> {
        let mut out: Vec<u32> = self
            .edge_tris
            .iter()
            .filter(|(_, t)| t[1] == NONE)
            .flat_map(|(e, _)| [e.0, e.1])
            .collect();
        out.sort_unstable();
        out.dedup();
        out
    }

    /// The vertex of triangle `t` that is neither `a` nor `b`.
    pub fn third(&self, t: u32, a: u32, b: u32) -> u32 {
        let tri = self.tris[t as usize];
        *tri.iter().find(|&&v| v != a && v != b).unwrap_or(&tri[0])
    }

    pub fn vertex(&self, v: u32) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::from(self.verts[v as usize])
    }

    /// A regular grid mesh of `nu × nv` vertices (row-major, `verts[j*nu + i]`), two triangles per
    /// cell split along alternating diagonals (so no direction is favoured), skipping cells with
    /// a missing (non-finite) corner.
    pub fn grid(nu: usize, nv: usize, verts: Vec<[f64; 3]>) -> TriMesh {
        let mut tris = Vec::with_capacity(2 * nu * nv);
        let ok = |i: usize| verts[i][0].is_finite();
        for j in 0..nv.saturating_sub(1) {
            for i in 0..nu.saturating_sub(1) {
                let (a, b, c, d) = (
                    j * nu + i,
                    j * nu + i + 1,
                    (j + 1) * nu + i,
                    (j + 1) * nu + i + 1,
                );
                if !(ok(a) && ok(b) && ok(c) && ok(d)) {
                    continue;
                }
                let (a, b, c, d) = (a as u32, b as u32, c as u32, d as u32);
                if (i + j) % 2 == 0 {
                    tris.push([a, b, d]);
                    tris.push([a, d, c]);
                } else {
                    tris.push([a, b, c]);
                    tris.push([b, d, c]);
                }
            }
        }
        TriMesh::new(verts, tris)
    }
}

impl TriMesh {
    /// The same vertices with only the triangles of the largest edge-connected component.
    /// A mesh that is one component already (the usual scan) is returned as it is: the same
    /// mesh the rebuild would give (every triangle, in order), without rebuilding its adjacency.
    pub fn largest_component(self) -> TriMesh {
        let nt = self.tris.len();
        let mut comp = vec![u32::MAX; nt];
        let mut sizes = Vec::new();
        for start in 0..nt {
            if comp[start] != u32::MAX {
                continue;
            }
            let id = sizes.len() as u32;
            let mut stack = vec![start as u32];
            comp[start] = id;
            let mut size = 0usize;
            while let Some(t) = stack.pop() {
                size += 1;
                let tri = self.tris[t as usize];
                for k in 0..3 {
                    if let Some(o) = self.across(tri[k], tri[(k + 1) % 3], t)
                        && comp[o as usize] == u32::MAX
                    {
                        comp[o as usize] = id;
                        stack.push(o);
                    }
                }
            }
            sizes.push(size);
        }
        if sizes.len() <= 1 {
            return self;
        }
        let Some(best) = (0..sizes.len()).max_by_key(|&i| sizes[i]) else {
            return self;
        };
        let tris = self
            .tris
            .iter()
            .zip(&comp)
            .filter(|(_, c)| **c as usize == best)
            .map(|(t, _)| *t)
            .collect();
        TriMesh::new(self.verts, tris)
    }
}
