"""Recognition: preprocessing, landmarks, geodesic mask, geodesics, embeddings, signatures, the gallery and evaluation."""
