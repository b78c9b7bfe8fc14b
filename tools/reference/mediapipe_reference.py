#!/usr/bin/env python3
"""Reference face landmarks from Google's MediaPipe, for visage's tests and bench.

Run once, with `pip install mediapipe==0.10.21`:

    python3 tools/reference/mediapipe_reference.py image assets/photo/astronaut.png \
        > tests/data/face/astronaut.mediapipe.json
    python3 tools/reference/mediapipe_reference.py video ../shared/data/video/megamind/frames \
        > target/megamind.mediapipe-plain.jsonl

`image` runs the static-image graphs (face detection short range, and face mesh with
`refine_landmarks=False`, i.e. the plain 468-point `face_landmark.tflite`); `video` runs face mesh in
video mode over a folder of frames in name order. Coordinates follow MediaPipe's pixel convention:
x and y in pixels of the frame, y down, z = z_norm × width (negative toward the camera).
"""
import json
import os
import sys

import cv2
import mediapipe as mp


def rgb(path):
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"cannot read {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def faces_of(result, width, height):
    faces = []
    for lms in result.multi_face_landmarks or []:
        faces.append([[p.x * width, p.y * height, p.z * width] for p in lms.landmark])
    return faces


def image(path):
    img = rgb(path)
    h, w = img.shape[:2]
    with mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=0.5) as det:
        d = det.process(img)
    boxes = []
    for x in d.detections or []:
        b = x.location_data.relative_bounding_box
        boxes.append({
            "score": x.score[0],
            "box": [b.xmin * w, b.ymin * h, (b.xmin + b.width) * w, (b.ymin + b.height) * h],
            "keypoints": [[k.x * w, k.y * h] for k in x.location_data.relative_keypoints],
        })
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1,
                                         refine_landmarks=False, min_detection_confidence=0.5) as fm:
        faces = faces_of(fm.process(img), w, h)
    json.dump({"mediapipe": mp.__version__, "width": w, "height": h, "detections": boxes,
               "faces": faces}, sys.stdout)
    print()


def video(folder):
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith((".jpg", ".jpeg", ".png")))
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1,
                                         refine_landmarks=False, min_detection_confidence=0.5,
                                         min_tracking_confidence=0.5) as fm:
        for k, name in enumerate(names):
            img = rgb(os.path.join(folder, name))
            h, w = img.shape[:2]
            faces = faces_of(fm.process(img), w, h)
            print(json.dumps({"frame": k, "name": name, "width": w, "height": h,
                              "landmarks": faces[0] if faces else None}))


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("image", "video"):
        raise SystemExit(__doc__)
    image(sys.argv[2]) if sys.argv[1] == "image" else video(sys.argv[2])
