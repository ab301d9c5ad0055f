"""Vocabulary tree (Nister & Stewenius, CVPR 2006) over FPFH, and the Viewpoint Pose Tree (VP-tree)
of Atanasov et al. used as the static classifier of paper 2.

* `VocabTree.build(features)`: hierarchical k-means with branching factor k and depth L (Atanasov:
  k = 16, L = 5; defaults here are smaller for CPU). Nodes with fewer than k features (or that
  k-means cannot split) become leaves early. Words are the leaves.
* `VPTree`: the database. Each training view of a hypothesis H(c, r) from a viewpoint is one
  document, labelled (class, yaw index, view index). As in the `vt::Database` used by Atanasov:
  idf weight w_i = ln(N / N_i) (N documents, N_i documents containing leaf word i; 1 when
  N_i = 0), a document vector is v[word] += w_word per descriptor, L1-normalised, and a query is
  scored by the L1 distance ||q - d||_1 in [0, 2], lower = more similar. With both vectors
  L1-normalised and non-negative, ||q - d||_1 = 2 - 2 sum_i min(q_i, d_i), which is how it is
  computed over the sparse words of q.
* Training from simulated views (scan -> segment -> FPFH bag per view) lives in
  `avr.aor.classifier.build_recogniser`, which also caches the database on disk.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse

from avr.aor import fpfh as fpfh_mod
from avr.aor.fpfh import FeatureParams  # noqa: F401  (defined with the features it sets)
from avr.aor import objects

_QUANTIZE_CHUNK = 8192   # features per chunk in the tree descent ([chunk, k, D] distances)


# ----------------------------------------------------------------------------------------------
# k-means

def kmeans(x, k: int, rng, iterations: int = 25):
    """Lloyd's k-means with k-means++ seeding. x [F, D] -> (centroids [k', D], labels [F]).

    Empty clusters are dropped, so k' <= k; k' < 2 means x cannot be split.
    """
    x = np.asarray(x, dtype=np.float64)
    F = len(x)
    x2 = np.sum(x * x, axis=1)
    # k-means++ seeding.
    centres = [x[rng.integers(F)]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:
            break
        c = x[rng.choice(F, p=d2 / total)]
        centres.append(c)
        d2 = np.minimum(d2, np.sum((x - c) ** 2, axis=1))
    centres = np.stack(centres)
    labels = np.full(F, -1)
    for _ in range(iterations):
        dist = x2[:, None] - 2.0 * x @ centres.T + np.sum(centres * centres, axis=1)[None, :]
        new = np.argmin(dist, axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=len(centres))
        sums = np.stack([np.bincount(labels, x[:, j], minlength=len(centres)) for j in range(x.shape[1])], 1)
        nonempty = counts > 0
        centres = sums[nonempty] / counts[nonempty, None]
        if not nonempty.all():  # relabel after dropping empty clusters
            labels = np.full(F, -1)
    dist = x2[:, None] - 2.0 * x @ centres.T + np.sum(centres * centres, axis=1)[None, :]
    labels = np.argmin(dist, axis=1)
    counts = np.bincount(labels, minlength=len(centres))
    keep = counts > 0
    remap = np.cumsum(keep) - 1
    return centres[keep], remap[labels]


# ----------------------------------------------------------------------------------------------
# The tree

@dataclass(frozen=True, eq=False)
class VocabTree:
    """Hierarchical k-means tree. Node 0 is the root."""
    centroids: np.ndarray   # [Nn, D]
    children: np.ndarray    # [Nn, k] int child node ids, -1 where absent
    leaf_word: np.ndarray   # [Nn] int word id of a leaf node, -1 for inner nodes
    branching: int
    depth: int

    @property
    def num_nodes(self) -> int:
        return len(self.centroids)

    @property
    def num_words(self) -> int:
        return int(self.leaf_word.max()) + 1

    @classmethod
    def build(cls, features, branching: int = 8, depth: int = 4, rng=0, iterations: int = 25,
              progress: bool = False) -> "VocabTree":
        """Hierarchical k-means over features [F, D]."""
        features = np.asarray(features, dtype=np.float64)
        if features.ndim != 2 or len(features) == 0:
            raise ValueError(f"VocabTree.build: features must be a non-empty [F, D] array, got {features.shape}")
        if branching < 2 or depth < 1:
            raise ValueError(f"VocabTree.build: need branching >= 2 and depth >= 1, got {branching}, {depth}")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        centroids = [features.mean(0)]
        children = [np.full(branching, -1)]
        level_nodes = [(0, np.arange(len(features)))]
        for level in range(depth):
            next_nodes = []
            for node, idx in level_nodes:
                if len(idx) < branching:   # too few features to split: stays a leaf
                    continue
                cents, labels = kmeans(features[idx], branching, rng, iterations)
                if len(cents) < 2:
                    continue
                for c in range(len(cents)):
                    child = len(centroids)
                    centroids.append(cents[c])
                    children.append(np.full(branching, -1))
                    children[node][c] = child
                    next_nodes.append((child, idx[labels == c]))
            if progress:
                print(f"VocabTree.build: level {level + 1}/{depth}: {len(next_nodes)} nodes", flush=True)
            level_nodes = next_nodes
            if not level_nodes:
                break
        children = np.stack(children)
        is_leaf = (children < 0).all(axis=1)
        leaf_word = np.full(len(children), -1)
        leaf_word[is_leaf] = np.arange(is_leaf.sum())
        return cls(np.stack(centroids), children, leaf_word, int(branching), int(depth))

    def quantize(self, features) -> np.ndarray:
        """Leaf word of each feature [F, D] -> [F] (greedy descent, k comparisons per level)."""
        features = np.asarray(features, dtype=np.float64)
        if features.ndim != 2 or features.shape[1] != self.centroids.shape[1]:
            raise ValueError(f"VocabTree.quantize: features must be [F, {self.centroids.shape[1]}], "
                             f"got {features.shape}")
        out = np.empty(len(features), dtype=np.int64)
        for start in range(0, len(features), _QUANTIZE_CHUNK):
            f = features[start:start + _QUANTIZE_CHUNK]
            node = np.zeros(len(f), dtype=np.int64)
            for _ in range(self.depth):
                ch = self.children[node]                              # [C, k]
                inner = ch[:, 0] >= 0
                if not inner.any():
                    break
                rows = np.nonzero(inner)[0]
                c = ch[rows]
                cent = self.centroids[np.maximum(c, 0)]               # [R, k, D]
                dist = np.sum((cent - f[rows, None, :]) ** 2, axis=-1)
                dist[c < 0] = np.inf
                node[rows] = c[np.arange(len(rows)), np.argmin(dist, axis=1)]
            out[start:start + len(f)] = self.leaf_word[node]
        return out


# ----------------------------------------------------------------------------------------------
# The VP-tree database

def _l1_rows(mat: sparse.csr_matrix) -> sparse.csr_matrix:
    sums = np.asarray(mat.sum(axis=1)).ravel()
    inv = np.where(sums > 0, 1.0 / np.where(sums > 0, sums, 1.0), 0.0)
    return sparse.diags(inv) @ mat


@dataclass(frozen=True, eq=False)
class VPTree:
    """Vocabulary tree + inverted database of labelled training views."""
    tree: VocabTree
    idf: np.ndarray                 # [W] word weights ln(N / N_i)
    doc_vectors: sparse.csc_matrix  # [D, W] L1-normalised tf-idf vectors (CSC: column slices)
    doc_labels: np.ndarray          # [D, 3] int (class, yaw index, view index)
    params: FeatureParams = field(default_factory=FeatureParams)

    @property
    def num_docs(self) -> int:
        return len(self.doc_labels)

    @classmethod
    def build(cls, tree: VocabTree, doc_features, doc_labels, params: FeatureParams | None = None) -> "VPTree":
        """Database of documents: doc_features list of [F_d, D] bags, doc_labels [D, 3]."""
        doc_labels = np.asarray(doc_labels, dtype=np.int64)
        if doc_labels.ndim != 2 or doc_labels.shape[1] != 3 or len(doc_labels) != len(doc_features):
            raise ValueError(f"VPTree.build: doc_labels must be [D, 3] with D = {len(doc_features)} "
                             f"documents, got {doc_labels.shape}")
        W = tree.num_words
        rows, cols = [], []
        for d, feats in enumerate(doc_features):
            words = tree.quantize(feats) if len(feats) else np.zeros(0, dtype=np.int64)
            rows.append(np.full(len(words), d))
            cols.append(words)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        counts = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(doc_labels), W))
        counts.sum_duplicates()
        n_i = np.bincount(counts.indices, minlength=W)
        N = len(doc_labels)
        idf = np.where(n_i > 0, np.log(N / np.maximum(n_i, 1)), 1.0)
        vectors = _l1_rows(counts @ sparse.diags(idf)).tocsc()
        return cls(tree, idf, vectors, doc_labels, params or FeatureParams())

    def query_vector(self, features) -> sparse.csr_matrix:
        """L1-normalised tf-idf vector [1, W] of a bag of features."""
        W = self.tree.num_words
        words = self.tree.quantize(features) if len(features) else np.zeros(0, dtype=np.int64)
        counts = np.bincount(words, minlength=W).astype(np.float64) * self.idf
        total = counts.sum()
        vec = counts / total if total > 0 else counts
        return sparse.csr_matrix(vec[None, :])

    def distances(self, features) -> np.ndarray:
        """L1 distance [D] in [0, 2] between the query bag and every document (lower = closer)."""
        q = self.query_vector(features)
        words, qv = q.indices, q.data
        if len(words) == 0:
            return np.full(self.num_docs, 2.0)
        sub = self.doc_vectors[:, words].tocoo()                  # docs sharing a word with q
        inter = np.bincount(sub.row, np.minimum(sub.data, qv[sub.col]), minlength=self.num_docs)
        return np.clip(2.0 - 2.0 * inter, 0.0, 2.0)

    def query(self, features, top: int | None = None):
        """Ranked documents: (indices [D or top] best first, L1 distances, labels [.., 3])."""
        dist = self.distances(features)
        order = np.argsort(dist, kind="stable")
        if top is not None:
            order = order[:top]
        return order, dist[order], self.doc_labels[order]

    def hypothesis_scores(self, features) -> np.ndarray:
        """Best (lowest) L1 distance per hypothesis h = class * 12 + yaw [276]; inf without documents."""
        dist = self.distances(features)
        h = objects.hypothesis_index(self.doc_labels[:, 0], self.doc_labels[:, 1])
        scores = np.full(objects.num_hypotheses(), np.inf)
        np.minimum.at(scores, h, dist)
        return scores

    def classify(self, features):
        """Top hypothesis: (class index, yaw index, L1 distance)."""
        order, dist, labels = self.query(features, top=1)
        return int(labels[0, 0]), int(labels[0, 1]), float(dist[0])

    def query_cloud(self, points, camera_position=None, top: int | None = None):
        """`query` on a segmented object cloud [P, 3], with the database's FPFH front end."""
        return self.query(self.params.bag(points, camera_position), top)

    def hypothesis_scores_cloud(self, points, camera_position=None) -> np.ndarray:
        """`hypothesis_scores` on a segmented object cloud [P, 3]. -> [276]."""
        return self.hypothesis_scores(self.params.bag(points, camera_position))

    # -- persistence
    def save(self, path, extra: dict | None = None) -> None:
        """Save to an .npz file (NumPy only, no pickle); `extra` arrays are stored alongside."""
        dv = self.doc_vectors.tocsr()
        extra = {f"extra_{k}": np.asarray(v) for k, v in (extra or {}).items()}
        np.savez_compressed(
            Path(path), **extra, centroids=self.tree.centroids, children=self.tree.children,
            leaf_word=self.tree.leaf_word, idf=self.idf, doc_data=dv.data, doc_indices=dv.indices,
            doc_indptr=dv.indptr, doc_shape=np.array(dv.shape), doc_labels=self.doc_labels,
            meta=np.array(json.dumps({"branching": self.tree.branching, "depth": self.tree.depth,
                                      "params": asdict(self.params), "format": 1})))

    @classmethod
    def load(cls, path, return_extra: bool = False):
        """Load a file written by `save`. -> VPTree, or (VPTree, extra dict) with return_extra."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            tree = VocabTree(z["centroids"], z["children"], z["leaf_word"], int(meta["branching"]),
                             int(meta["depth"]))
            dv = sparse.csr_matrix((z["doc_data"], z["doc_indices"], z["doc_indptr"]),
                                   shape=tuple(z["doc_shape"])).tocsc()
            vp = cls(tree, z["idf"], dv, z["doc_labels"], FeatureParams(**meta["params"]))
            if return_extra:
                return vp, {k[len("extra_"):]: z[k] for k in z.files if k.startswith("extra_")}
            return vp
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"{path}: not a VP-tree file ({err})") from err
