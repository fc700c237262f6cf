"""The `facescan code` commands: train the compact face code (and its verifier) on a training dataset."""

from __future__ import annotations

from facescan.errors import FacescanError


def register(tree) -> None:
    """Add `code train` to the command tree."""
    p = tree.add("train", group="code", help="learn the face code's reference face and projection, and its "
                 "verification threshold, on a training dataset whose subjects are never test subjects")
    p.add_argument("--dataset", required=True, help="training dataset folder ('facescan sim dataset ... --out DIR')")
    p.add_argument("--out", default=None, help="model file (default: $FACESCAN_CODE_MODEL or the user cache)")
    p.add_argument("--processes", type=int, default=2, help="worker processes (default 2)")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    if args.processes < 1:
        raise FacescanError(f"--processes must be at least 1, got {args.processes}")
    from facescan.evaluation.codes import train_on_dataset
    from facescan.recognition import face_code
    from facescan.recognition.verification import DEFAULT_FAR, verifier_path

    model, verifier = train_on_dataset(args.dataset, processes=args.processes, progress=True)
    path = model.save(args.out or face_code.default_model_path())
    verifier.save(verifier_path(path))
    print(f"wrote the face-code model ({model.dim} numbers, region {model.region}, "
          f"{model.meta['training_subjects']} training subjects) to {path}, and its verifier (default threshold "
          f"{verifier.default_threshold:.3f} at FAR {DEFAULT_FAR:g}) to {verifier_path(path)}")
    return 0
