//! k-nearest-neighbour queries over a cloud (kiddo's immutable k-d tree, f32, 3D).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::Point;

pub struct KnnIndex {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl KnnIndex {
    pub fn new(points: &[Point]) -> Self {
        Self { tree: ImmutableKdTree::new_from_slice(points), len: points.len() }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Indices of the `k` nearest points to `query` (itself included when it is in the cloud), nearest first,
    /// with their squared distances. Returns fewer when the cloud has fewer than `k` points.
    pub fn nearest(&self, query: &Point, k: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else { return Vec::new() };
        self.tree.nearest_n::<SquaredEuclidean>(query, k).into_iter().map(|n| (n.item as u32, n.distance)).collect()
    }
}
