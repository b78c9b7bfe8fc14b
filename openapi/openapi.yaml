openapi: 3.1.0
info:
  title: visage
  version: 0.1.0
  description: |
    Transfers facial animation from 2D video onto 3D face meshes (Zhao & Tai, dual Laplacian deformation).
    Create a session from a neutral mesh and its feature vertices (the system is factored once), then post
    frames of tracked 2D feature points, 2D displacements or 3D displacements and receive the deformed mesh.

    Conventions: image coordinates are pixels with y down; mesh coordinates are the upload's units with y up,
    the face looking down +Z. Results are always in the uploaded vertex order and count. For glTF/GLB uploads
    the vertex order is every triangle primitive of every mesh in the default scene, depth-first in
    scene-graph order, primitives in order, node transforms applied (a mesh instanced twice counts once);
    `gltf_mesh` selects a single mesh instead. Errors are RFC 9457 problem+json.
security:
  - apiKey: []
servers:
  - url: /
    description: The server this document was fetched from (`GET /openapi.yaml`); the address is VISAGE_ADDR.
paths:
  /:
    get:
      summary: The browser page (viewer, clip player, webcam mode)
      description: |
        A page served from the binary itself (`assets/web/`, three.js 0.187.0 under MIT): list and pick sessions,
        create one from the sample face or an uploaded OBJ/GLB, see the neutral mesh, play the sample video or a
        folder of frames through a track, drive the mesh from a webcam (JPEG frames to a `landmarks` track, binary
        positions back, one frame in flight), and download the clip as GLB. It loads nothing from elsewhere.
      operationId: getPage
      security: []
      responses:
        '200':
          description: The page.
          content:
            text/html:
              schema: {type: string}
              example: "<!doctype html>"
  /viewer:
    get:
      summary: The browser page (the same as /)
      operationId: getViewer
      security: []
      responses:
        '200':
          description: The page.
          content:
            text/html:
              schema: {type: string}
              example: "<!doctype html>"
  /web/{file}:
    parameters:
      - {name: file, in: path, required: true, schema: {type: string}, description: "A file of the page, a path that may hold '/' (e.g. viewer.js, three/build/three.module.js).", example: viewer.js}
    get:
      summary: One of the page's static files
      operationId: getWebFile
      security: []
      responses:
        '200':
          description: "The file (JavaScript, CSS, HTML or text), with cache-control no-cache."
          content:
            text/javascript:
              schema: {type: string}
              example: "// visage's page"
            text/css:
              schema: {type: string}
            text/html:
              schema: {type: string}
            text/plain:
              schema: {type: string}
        '404': {$ref: '#/components/responses/NotFound'}
  /healthz:
    get:
      summary: Liveness
      operationId: healthz
      security: []
      responses:
        '200':
          description: The process is alive.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Health'}
              example: {status: ok}
  /readyz:
    get:
      summary: Readiness (503 while shutting down)
      operationId: readyz
      security: []
      responses:
        '200':
          description: Ready for traffic.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Ready'}
              example: {status: ready, sessions: 2, session_bytes: 37392688}
        '503': {$ref: '#/components/responses/Unavailable'}
  /metrics:
    get:
      summary: Prometheus metrics
      operationId: metrics
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '403': {$ref: '#/components/responses/Forbidden'}
        '200':
          description: Text exposition format (requests by route and status, latency histograms, sessions live, session bytes, solve time and iterations).
          content:
            text/plain:
              schema: {type: string}
              example: "# TYPE visage_sessions_active gauge\nvisage_sessions_active 1\n"
  /openapi.yaml:
    get:
      summary: This document
      operationId: openapi
      security: []
      responses:
        '200':
          description: The OpenAPI document.
          content:
            application/yaml:
              schema: {type: string}
              example: "openapi: 3.1.0\n"
  /v1/landmarks:
    post:
      summary: Faces and their 468 landmarks on one image
      description: |
        Static mode, no session needed: MediaPipe's short-range face detector on the whole image (letterboxed),
        then its 468-point landmark model on each face's region. Grey, 16-bit and CMYK images are converted to
        8-bit RGB. An image without a face answers 200 with `faces: []`. Coordinates follow MediaPipe's pixel
        convention: x and y in pixels, y down; z = z_norm x width, negative toward the camera.
      operationId: postLandmarks
      parameters:
        - {name: max_faces, in: query, required: false, schema: {type: integer, minimum: 1, maximum: 16}, description: "Faces to return at most, best first (default 1).", example: 1}
      requestBody:
        required: true
        content:
          image/png:
            schema: {type: string, contentMediaType: image/png}
          image/jpeg:
            schema: {type: string, contentMediaType: image/jpeg}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The faces found, best first.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/LandmarksResult'}
              example: {width: 320, height: 240, faces: [{score: 0.966, box: [111.2, 75.0, 213.8, 177.6], presence: 1.0, landmarks: [[159.3, 140.2, -8.9], [159.6, 131.4, -23.0]]}]}
        '400': {$ref: '#/components/responses/BadRequest'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/sessions:
    post:
      summary: Create a deformation session (imports, welds, builds operators and factors now; its definition is stored before 201, so it survives restarts)
      operationId: createSession
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/CreateSession'}
            examples:
              sample:
                summary: The built-in sample face with its own features and reference points
                value: {sample: face}
              flat:
                summary: A flat-buffer mesh
                value:
                  mesh: {positions: [0, 0, 0, 1, 0, 0, 0, 1, 0, 1, 1, 0.2], indices: [0, 1, 2, 1, 3, 2]}
                  features: [0, 3]
                  mouth_corners: [0, 1]
                  reference_points: [[100, 200], [150, 180]]
                  options: {constraints: soft, handle_weight: 10, tolerance: 1.0e-5}
              mediapipe:
                summary: The sample face driven by MediaPipe's 478 landmarks (correspondence found automatically); reference truncated here, a real request gives 478 points
                value:
                  sample: face
                  landmarks: {scheme: mediapipe, reference: [[360.2, 301.5, -20.1], [361.0, 280.4, -35.2]]}
                  smoothing: {min_cutoff: 1.0, beta: 0.01}
              ibug68:
                summary: dlib's 68 points with explicit vertices (truncated), a perspective camera and no anchors
                value:
                  sample: face
                  landmarks: {scheme: ibug68, vertices: [10, 20], reference: [[100, 200], [110, 210]]}
                  camera: {focal_px: 1400, center: [320, 240]}
                  anchors: []
                  head_pose: remove
          multipart/form-data:
            schema:
              type: object
              additionalProperties: false
              required: [mesh, config]
              properties:
                mesh:
                  type: string
                  contentMediaType: application/octet-stream
                  description: An OBJ, GLB or glTF (embedded buffers only) file. The format comes from the part's content type (model/obj, model/gltf-binary, model/gltf+json) or the file's first bytes, never from the name.
                config:
                  $ref: '#/components/schemas/CreateSession'
                reference_image:
                  type: string
                  contentMediaType: image/png
                  description: Optional neutral video frame (PNG or JPEG) for image tracks.
            example:
              config: {features: [268, 1401, 3615, 2509, 1507, 1528, 3742, 3721, 4857, 1140, 3360, 1147, 5708, 6213, 0, 5518], mouth_corners: [12, 13], reference_points: [[210, 160], [280, 168], [360, 168], [430, 160], [222, 210], [282, 212], [358, 212], [418, 210], [320, 290], [292, 306], [348, 306], [320, 318], [268, 372], [372, 372], [320, 360], [320, 392]]}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '201':
          description: Created. `Location` names the session.
          links:
            getSession: {operationId: getSession, parameters: {id: '$response.body#/id'}, description: The session created.}
            deleteSession: {operationId: deleteSession, parameters: {id: '$response.body#/id'}}
            getSessionMesh: {operationId: getSessionMesh, parameters: {id: '$response.body#/id'}}
            postFrame: {operationId: postFrame, parameters: {id: '$response.body#/id'}}
            postAnimation: {operationId: postAnimation, parameters: {id: '$response.body#/id'}}
            createTrack: {operationId: createTrack, parameters: {id: '$response.body#/id'}}
            openStream: {operationId: openStream, parameters: {id: '$response.body#/id'}}
          headers:
            Location:
              schema: {type: string}
              example: /v1/sessions/3f6c2a9d0b7e4e41a2c85d1f90b3e7aa
          content:
            application/json:
              schema: {$ref: '#/components/schemas/SessionSummary'}
              example: &summary
                id: 3f6c2a9d0b7e4e41a2c85d1f90b3e7aa
                uploaded_vertices: 13100
                welded_vertices: 13100
                solve_vertices: 13100
                triangles: 25608
                components: 1
                held_components: []
                features: 16
                anchors: 4210
                factor_nnz: 1437129
                factor_bytes: 12264744
                session_bytes: 18696344
                degenerate_triangles: 0
                collapsed_triangles: 0
                boundary_edges: 592
                nonmanifold_edges: 0
                tolerance: 0.000254
                source_format: mesh
                has_reference_points: true
                points: 16
                feature_vertices: [1201, 1265, 1291, 1355, 2419, 2444, 2472, 2497, 5683, 6231, 6251, 6533, 8921, 8983, 8300, 9870]
                mouth_corners: [12, 13]
                reference_points: [[230, 154], [294, 160], [346, 160], [410, 154], [236, 200], [284, 200], [356, 200], [404, 200], [320, 260], [294, 272], [346, 272], [320, 286], [258, 334], [382, 334], [320, 330], [320, 352]]
                anchors_mode: auto
                head_pose: remove
                landmarks: null
                build_ms: 116.3
                timings: {weld_ms: 8.1, operators_ms: 27.0, assembly_ms: 9.3, symbolic_ms: 14.0, numeric_ms: 20.6, total_ms: 80.2}
        '400': {$ref: '#/components/responses/BadRequest'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
        '507': {$ref: '#/components/responses/StoreFull'}
    get:
      summary: List sessions (most recently used first)
      operationId: listSessions
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: Summaries of sessions in memory, and the ids of stored sessions whose factor is not built now (after a restart or an eviction; any request to one rebuilds it with the same id).
          content:
            application/json:
              schema:
                type: object
                required: [sessions, stored]
                properties:
                  sessions:
                    type: array
                    items: {$ref: '#/components/schemas/SessionSummary'}
                  stored:
                    type: array
                    items: {type: string}
              example:
                sessions: [*summary]
                stored: [9f2c1b7a0d3e4c5b8a6f1e2d3c4b5a69]
  /v1/sessions/{id}:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    get:
      summary: One session's summary
      operationId: getSession
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: The summary.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/SessionSummary'}
              example: *summary
        '404': {$ref: '#/components/responses/NotFound'}
    delete:
      summary: Delete a session
      operationId: deleteSession
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '204': {description: Deleted.}
        '404': {$ref: '#/components/responses/NotFound'}
  /v1/sessions/{id}/mesh:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    get:
      summary: The neutral mesh as GLB (the uploaded asset for GLB uploads)
      operationId: getSessionMesh
      parameters:
        - {name: plain, in: query, required: false, schema: {type: boolean, default: false}, description: "true: the session's mesh alone, one primitive in upload order and world units (the order binary frame positions index directly), without the uploaded asset's other meshes, materials and nodes.", example: true}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: GLB bytes.
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
  /v1/sessions/{id}/frames:
    parameters:
      - $ref: '#/components/parameters/SessionId'
      - {name: precision, in: query, required: false, schema: {type: integer, minimum: 0, maximum: 9}, description: "Decimal places of JSON positions (mesh units; default every digit, about 19 bytes a number; 4 takes about 8). Binary and GLB answers are f32 whatever this says.", example: 4}
    post:
      summary: Deform one frame
      description: |
        Give exactly one of `points` (pixels, y down), `landmarks` (pixels, `[x, y]` or `[x, y, z]`
        with MediaPipe's z, `null` for a missed point), `displacements` (pixels, y down) or
        `displacements_3d` (mesh units), one entry per session point (the features, or the landmark
        scheme's points). `presence` marks points as missing; a missing point has no influence on the
        frame (an exact low-rank correction of the factored system, soft constraints only).
        With `head_pose: remove` (the session default) the head's rigid motion is fitted to
        `points`/`landmarks` and removed before the transfer; `stats.head_pose` reports it relative to
        the reference frame, and GLB output carries it as the transform of a root node `head_pose`.
        `displacements` and `displacements_3d` never get a pose fit.
        The output format follows `Accept`: application/json (default), application/octet-stream
        (little-endian f32 x, y, z per uploaded vertex; stats in headers) or model/gltf-binary.
        Frames warm-start from the recent frame of the same `stream` key, else the nearest recent frame,
        unless `warm_start` is false; without smoothing the answer agrees with a cold start within the
        tolerance.
        When the session's mesh has morph targets (a GLB/glTF upload with targets, or `mesh.morph_targets`),
        every JSON answer also carries `weights`: one per target, in the summary's `morph_targets` order, in
        [0, 1], the bounded least-squares fit of the targets to the solved mesh (area-weighted over the vertices
        the targets move, ridge 1e-3 relative to each target's own size). With `"output": "weights"` the answer
        holds only the weights: JSON `{weights, stats}`, application/octet-stream little-endian f32 weights
        (`x-target-count`), or model/gltf-binary the uploaded asset unchanged with its meshes' `weights` set
        (the rig pose). A session without morph targets answers `output: weights` with 422.
        A batch, `{"frames": [...], "stream", "output", "exaggeration"}`, solves its frames in order on one
        stream in one job (each warm-starts from the one before: the answers are those of the same frames sent
        one at a time with one `stream` key) and answers JSON `{"frames": [...]}`, each entry a single frame's
        answer, or application/octet-stream, the frames' buffers back to back (`x-frame-count`; `x-iterations`
        and `x-converged` one per frame, comma-separated). At most the server's animation frame limit per batch
        (413); model/gltf-binary is a 406 (a clip as one glTF is `/animations`). An error in a frame names it
        (`frames[2].points[5]`); no frame of a failed batch is answered, the frames before it stay in the
        stream's warm start.
      operationId: postFrame
      requestBody:
        required: true
        content:
          application/json:
            schema:
              oneOf:
                - {$ref: '#/components/schemas/FrameRequest'}
                - {$ref: '#/components/schemas/FrameBatch'}
            examples:
              batch:
                summary: Three frames of one stream in one request
                value: {stream: clip-7, frames: [{displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-2, -1], [2, -1], [0, 0], [0, 3]]}, {displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-4, -3], [4, -3], [0, -1], [0, 6]]}, {displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-8, -6], [8, -6], [0, -2], [0, 10]]}]}
              points:
                value: {points: [[230, 154], [294, 160], [346, 160], [410, 154], [236, 200], [284, 200], [356, 200], [404, 200], [320, 260], [294, 272], [346, 272], [320, 286], [258, 334], [382, 334], [320, 330], [320, 352]]}
              displacements:
                value: {displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-8, -6], [8, -6], [0, -2], [0, 10]], exaggeration: 1.5}
              depth:
                value: {displacements_3d: [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0.2], [0, -0.5, 0.1]]}
              landmarks:
                summary: Detector points with one missed, smoothed in a named stream
                value: {landmarks: [[230, 154], [294, 160], [346, 160], [410, 154], [236, 200], [284, 200], [356, 200], [404, 200], [320, 260], [294, 272], [346, 272], [320, 286], [258, 334], [382, 334], null, [320, 352]], smoothing: {min_cutoff: 1.0, beta: 0.01}, stream: webcam-1, time: 0.033}
              weights:
                summary: Only the avatar's own morph-target weights (a session with morph targets)
                value: {displacements_3d: [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0.2], [0, -0.5, 0.1]], output: weights}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The deformed mesh, or its morph-target weights.
          headers:
            x-vertex-count: {schema: {type: integer}, description: "Vertices in the body (binary output)."}
            x-target-count: {schema: {type: integer}, description: "Weights in the body (binary output with output weights)."}
            x-iterations: {schema: {type: string}, description: "Linear solves used (a batch: one per frame, comma-separated)."}
            x-frame-count: {schema: {type: integer}, description: "Frames in the body (a batch, binary output)."}
            x-max-move: {schema: {type: string}, description: "Last step's largest vertex move, mesh units (binary output)."}
            x-max-feature-error: {schema: {type: string}, description: "Largest feature-to-target distance, mesh units (binary output)."}
            x-solve-ms: {schema: {type: string}, description: "Solve time, ms (binary output)."}
            x-converged: {schema: {type: string}, description: "true when the frame met its stopping rule (see FrameStats.settled; binary output; a batch: one per frame, comma-separated)."}
            x-settled: {schema: {type: string, enum: [fixed_point, stalled, capped, recovered]}, description: "How the frame's iteration ended, as FrameStats.settled (one frame)."}
            x-implausible-reason: {schema: {type: string, enum: [displacement, diverged]}, description: "Why the frame is implausible, when it is (FrameStats.implausible_reason)."}
            x-head-pose: {schema: {type: string}, description: "The head pose as compact JSON {rotation, translation, scale} (binary and GLB output, when fitted)."}
            x-pose-rms-px: {schema: {type: string}, description: "Pose-fit RMS over the rigid points, pixels (when fitted)."}
            x-implausible: {schema: {type: string}, description: "true when the answer should not be trusted: the largest displacement is implausibly large, or the solve diverged and the answer is the stream's last good mesh (x-implausible-reason)."}
            x-max-displacement: {schema: {type: string}, description: "Largest handle displacement, mesh units."}
            x-missing-points: {schema: {type: integer}, description: "Points missing in this frame (when any)."}
          content:
            application/json:
              schema:
                oneOf:
                  - {$ref: '#/components/schemas/FrameResult'}
                  - {$ref: '#/components/schemas/FrameBatchResult'}
              example: {positions: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0], stats: {iterations: 2, max_move: 1.2e-6, max_feature_error: 3.0e-6, converged: true, solve_ms: 4.1, head_pose: {rotation: [0.01, 0.13, 0.0, 0.99], translation: [0.4, -0.1, 0.0], scale: 1.02}, pose_rms_px: 0.6, outliers: [14, 15], missing: [], expression_share: 0.93, expression_residual: 0.02, max_displacement: 0.8, implausible: false, pose_held: false}}
            application/octet-stream:
              schema: {type: string, contentMediaType: application/octet-stream}
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '406': {$ref: '#/components/responses/NotAcceptable'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/sessions/{id}/animations:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    post:
      summary: Deform a whole clip and return it as one animated GLB
      description: |
        Frames are solved in order with warm starts (long clips in one warm-chained chunk per core). Output by
        `Accept` (default model/gltf-binary): one GLB holding the neutral mesh (the uploaded asset for GLB
        uploads) with morph targets and an animation of the morph weights at `fps`, linear between keys;
        application/octet-stream (every frame's little-endian f32 x, y, z per vertex, back to back; `x-frame-count`);
        or application/json. Encoding `frames` stores one morph target per frame (exact); `basis` (default)
        a truncated SVD whose largest vertex error stays within `tolerance` × bounding-box diagonal, reported in
        `x-max-error`. Targets whose vertices mostly do not move use sparse accessors; meshes that do not move at
        all get no targets. Encoding `rig` (sessions whose mesh has morph targets; else 422) drives the avatar's
        own targets: each frame's weights are fitted as for `/frames`, and the GLB is the uploaded asset with one
        weight animation of its own targets and no new targets (a few bytes a frame beyond the asset); JSON is
        `{fps, targets, frames: [{weights, stats}]}` and application/octet-stream every frame's little-endian f32
        weights back to back (`x-frame-count` × `x-target-count`). JSON frames of the other encodings carry
        `weights` too when the mesh has targets.
      operationId: postAnimation
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/AnimationRequest'}
            example:
              fps: 25
              encoding: basis
              tolerance: 1.0e-4
              frames:
                - {displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-4, -3], [4, -3], [0, -1], [0, 5]]}
                - {displacements: [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [-8, -6], [8, -6], [0, -2], [0, 10]], exaggeration: 1.5}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The clip.
          headers:
            x-frame-count: {schema: {type: integer}, description: "Frames in the clip."}
            x-vertex-count: {schema: {type: integer}, description: "Vertices per frame (binary output)."}
            x-morph-targets: {schema: {type: integer}, description: "Morph targets in the GLB."}
            x-encoding: {schema: {type: string}, description: "frames, basis or rig."}
            x-target-count: {schema: {type: integer}, description: "Weights per frame (binary output, encoding rig)."}
            x-max-error: {schema: {type: string}, description: "Largest vertex error of the GLB against the solved frames, mesh units."}
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
            application/octet-stream:
              schema: {type: string, contentMediaType: application/octet-stream}
            application/json:
              schema:
                type: object
                required: [fps, frames]
                properties:
                  fps: {type: number}
                  targets: {type: array, items: {type: string}, description: "The morph targets the weights drive (encoding rig)."}
                  frames: {type: array, items: {$ref: '#/components/schemas/FrameResult'}}
              example: {fps: 25, frames: [{positions: [0.0, 0.0, 0.0], stats: {iterations: 1, max_move: 1.0e-6, max_feature_error: 2.0e-6, converged: true, solve_ms: 3.4}}]}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '406': {$ref: '#/components/responses/NotAcceptable'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/sessions/{id}/stream:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    get:
      summary: A WebSocket of frames in and faces out (one video may drive several sessions)
      description: |
        Upgrades to a WebSocket (RFC 6455; send `Connection: Upgrade`, `Upgrade: websocket`). OpenAPI cannot describe
        the messages, so here they are in words (docs/api.md has a runnable client):

        * **In:** a binary message is a frame image (JPEG or PNG) for the stream's track; a text message is a JSON
          frame as `POST /v1/sessions/{id}/frames` takes it (points, displacements, displacements_3d or landmarks,
          with `time`). Client messages are numbered from 0.
        * **Out, `format=json`:** one text message per target session per answered frame,
          `{"frame": k, "session": ID, "positions": [x, y, z, ...], "stats": {...}}` (`weights` in place of
          `positions` with `output=weights`); `stats` adds `dropped` (frames dropped before this one), `server_ms`,
          `face` and `time`. A frame that fails answers `{"error": {problem+json, "frame": k, "session": ID}}` and
          the stream goes on.
        * **Out, `format=binary` (default):** one binary message per target per answered frame: a 64-byte
          little-endian header (u32 frame, u32 dropped, f64 time or NaN, f32 server ms, u16 flags: 1 face,
          2 converged, 4 implausible, 8 dropped before, 16 head pose; u16 session index, 0 this session, k the
          k-th of `also`; u32 value count; u32 landmark count; head pose rotation x, y, z, w, translation x, y, z
          and scale as f32), then the f32 values, then the landmarks (x, y, z f32 each, with `landmarks=true`).
        * **Latest wins:** while a frame is solved, a newer message replaces the one waiting, so a fast sender drops
          stale frames instead of queueing them; drops are counted in the next answer and in
          `visage_stream_frames_dropped`.
        * **Close codes:** 1009 for a message over `VISAGE_MAX_BODY_BYTES`, 1012 when the server drains
          (reconnect, with `track` to continue), 1001 after 60 s without a message or pong. The server pings
          every 20 s.
        * **State:** the stream runs on a track (the `x-track-id` header of the 101 answer names it), stored every
          half second and when the stream ends; `track=` continues it, on any replica.
        * **Imitation:** `also=ID,ID:1.5` (at most 16) drives those sessions too: an image is detected once and its
          face drives each of them, from the person's first frame as their neutral, with the exaggeration after
          the colon.

        Browsers cannot set a WebSocket's headers: they pass the key as `access_token` (RFC 6750 §2.3).
      operationId: openStream
      parameters:
        - {name: format, in: query, required: false, schema: {type: string, enum: [binary, json]}, description: "Answer encoding (default binary)."}
        - {name: output, in: query, required: false, schema: {type: string, enum: [positions, weights]}, description: "What answers hold (default positions); weights need morph targets on every session."}
        - {name: also, in: query, required: false, schema: {type: string}, description: "Other sessions to drive, `ID` or `ID:exaggeration`, comma-separated, at most 16."}
        - {name: track, in: query, required: false, schema: {type: string, pattern: '^[0-9a-f]{32}$'}, description: "A track of this session to continue (default: a new one)."}
        - {name: method, in: query, required: false, schema: {type: string, enum: [landmarks, lk]}, description: "The new track's method (default landmarks when the session can take it)."}
        - {name: reference, in: query, required: false, schema: {type: string, enum: [session, first_frame]}, description: "The new track's reference, as POST .../tracks."}
        - {name: exaggeration, in: query, required: false, schema: {type: number, minimum: 0, maximum: 10}, description: "This session's exaggeration (default 1)."}
        - {name: landmarks, in: query, required: false, schema: {type: boolean}, description: "With binary positions: the face's landmarks after each answer."}
        - {name: precision, in: query, required: false, schema: {type: integer, minimum: 0, maximum: 9}, description: "Decimal places of JSON positions (mesh units; default every digit, about 19 bytes a number; 4 takes about 8). Binary and GLB answers are f32 whatever this says.", example: 4}
        - {name: access_token, in: query, required: false, schema: {type: string}, description: "The API key, for browsers (RFC 6750 §2.3); otherwise send Authorization."}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '101':
          description: Switching to the WebSocket protocol; `x-track-id` names the stream's track.
          headers:
            x-track-id: {schema: {type: string}}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409':
          description: The session already holds its most tracks.
          content:
            application/problem+json:
              schema: {$ref: '#/components/schemas/Problem'}
        '422': {$ref: '#/components/responses/Invalid'}
        '426':
          description: Not a WebSocket upgrade request.
          content:
            application/problem+json:
              schema: {$ref: '#/components/schemas/Problem'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/sessions/{id}/tracks:
    parameters:
      - $ref: '#/components/parameters/SessionId'
    post:
      summary: Start an image track (an independent video stream) on a session
      description: |
        Two methods. `landmarks`: every frame's face is detected (MediaPipe's short-range detector and 468-point
        landmark model, run in video mode) and its 3D landmarks go through the pipeline as `{"landmarks": ...}`
        frames do; the session needs 16 features or the `mediapipe` landmark scheme, and no reference image. Its
        reference frame is the session's reference (`reference_points`, `landmarks.reference`, or the face detected on
        `reference_image`), else the track's first frame with a face; a detected reference has its expression
        estimated and taken away (the session's `neutral`), and `neutral_refine` moves the neutral on to calmer frames. `lk`: the paper's pyramidal Lucas-Kanade from
        the reference points on the session's reference_image. Without a body (or without `method`) the method is
        `lk` when the client gave the reference points at creation, else `landmarks`. The track's state is stored
        beside the session's definition, so every replica sharing the store can continue it.
      operationId: createTrack
      requestBody:
        required: false
        content:
          application/json:
            schema: {$ref: '#/components/schemas/CreateTrack'}
            example: {method: landmarks}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '201':
          description: Created; `Location` names the track.
          links:
            getTrack: {operationId: getTrack, parameters: {id: '$request.path.id', track: '$response.body#/id'}, description: The track created.}
            deleteTrack: {operationId: deleteTrack, parameters: {id: '$request.path.id', track: '$response.body#/id'}}
            postTrackFrames: {operationId: postTrackFrames, parameters: {id: '$request.path.id', track: '$response.body#/id'}}
            postTrackAnimation: {operationId: postTrackAnimation, parameters: {id: '$request.path.id', track: '$response.body#/id'}}
            getTrackAnimation: {operationId: getTrackAnimation, parameters: {id: '$request.path.id', track: '$response.body#/id'}}
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/TrackSummary'}
              example: {id: 9c1d0a7e3b5f4e2a8d6c4b2a0e8f6d4c, method: lk, frames: 0, points: [[230, 154], [294, 160]], status: [corrected, corrected], confidence: [1.0, 1.0]}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '409':
          description: Too many tracks on this session (64).
          content:
            application/problem+json:
              schema: {$ref: '#/components/schemas/Problem'}
        '422': {$ref: '#/components/responses/Invalid'}
  /v1/sessions/{id}/tracks/{track}:
    parameters:
      - $ref: '#/components/parameters/SessionId'
      - $ref: '#/components/parameters/TrackId'
    get:
      summary: A track's state
      operationId: getTrack
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: Frames processed, last good points and their status.
          content:
            application/json:
              schema: {$ref: '#/components/schemas/TrackSummary'}
              example: {id: 9c1d0a7e3b5f4e2a8d6c4b2a0e8f6d4c, method: lk, frames: 30, points: [[231.2, 150.8]], status: [corrected], confidence: [0.97]}
        '404': {$ref: '#/components/responses/NotFound'}
    delete:
      summary: Delete a track
      operationId: deleteTrack
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '204': {description: Deleted.}
        '404': {$ref: '#/components/responses/NotFound'}
  /v1/sessions/{id}/tracks/{track}/frames:
    parameters:
      - $ref: '#/components/parameters/SessionId'
      - $ref: '#/components/parameters/TrackId'
      - $ref: '#/components/parameters/IdempotencyKey'
      - {name: output, in: query, required: false, schema: {type: string, enum: [positions, weights]}, description: "positions (default), or weights: only the mesh's own morph-target weights per frame (JSON without positions, little-endian f32 with x-target-count, or the rig pose as GLB; 422 without morph targets).", example: positions}
      - {name: landmarks, in: query, required: false, schema: {type: boolean, default: false}, description: "The face's 468 landmarks in the answer. With binary positions of one frame: they follow the positions in the body (f32 x, y, z, pixels), x-landmark-count says how many (0: no face on the frame, or an lk track). With JSON weights (output=weights): a landmarks field, which weights-only JSON otherwise leaves out to stay small; JSON positions always carry it. 422 with GLB, binary weights, or a binary batch.", example: true}
      - {name: precision, in: query, required: false, schema: {type: integer, minimum: 0, maximum: 9}, description: "Decimal places of JSON positions (mesh units; default every digit, about 19 bytes a number; 4 takes about 8). Binary and GLB answers are f32 whatever this says.", example: 4}
    post:
      summary: Track video frames and deform the mesh
      description: |
        One `image/png` or `image/jpeg` body, or a `multipart/form-data` body of several images in order.

        A `landmarks` track finds the face on every frame (the detector on the first frame and after the face is
        lost, else the region from the previous frame's landmarks) and answers `face` (`score`, `box`, `detected`)
        and, in JSON, its 468 `landmarks` ([x, y, z]: pixels, y down, z = z_norm x width, negative toward the
        camera); `points` are the session's points among them and `status` is `detected` or `missing`. A frame
        with no face answers 200 with `stats.face: false`, `face: null`, the previous frame's mesh (the neutral
        mesh before any face), and counts as a frame. With several faces the track follows the one nearest the
        previous.

        An `lk` track's frames are the reference image's size. Each frame is tracked from the previous one (pyramidal Lucas-Kanade, 21x21 window,
        3 levels, forward-backward check), then re-registered against the reference image warped by the face's
        motion (drift correction); a point that is not found is predicted, counts as missing for the deformation,
        and is re-acquired later (`status`, `confidence`). A point whose reference window is flat (`texture` under
        0.12 in the track's summary) is predicted in every frame. Frames of one track are processed one at a time in
        arrival order. Output follows `Accept` as for `/frames`; a batch answers JSON (`frames` array) or
        concatenated binary buffers.

        The track's small state (points, status, motion, frame count) is stored beside the session's definition
        before the answer, so any replica sharing the store continues the track (from the reference image, for
        one frame) after a failover or a restart. A batch resent with the same `Idempotency-Key` as the last one
        (its answer was lost) runs again from the state before it: frame numbers neither skip nor repeat.
      operationId: postTrackFrames
      requestBody:
        required: true
        content:
          image/png:
            schema: {type: string, contentMediaType: image/png}
          image/jpeg:
            schema: {type: string, contentMediaType: image/jpeg}
          multipart/form-data:
            schema:
              type: object
              additionalProperties: {type: string, contentMediaType: image/png}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The deformed mesh with the tracked points.
          headers:
            x-frame-count: {schema: {type: integer}, description: "Frames in the body (binary output)."}
            x-target-count: {schema: {type: integer}, description: "Weights per frame (binary output with output weights)."}
            x-landmark-count: {schema: {type: integer}, description: "Landmarks after the positions (binary output with landmarks=true)."}
            x-face: {schema: {type: string, enum: ['true', 'false']}, description: "landmarks tracks, binary output of one frame: whether a face was found."}
            x-neutral-revision: {schema: {type: integer}, description: "landmarks tracks, binary output of one frame: stats.neutral_revision."}
            x-head-pose: {schema: {type: string}, description: "Binary output of one frame: the head pose as JSON (rotation [x, y, z, w], translation, scale), as in a JSON answer; the other stats are x-iterations, x-solve-ms, x-max-move, x-converged and the rest, as for /frames."}
          content:
            application/json:
              schema:
                description: 'One frame for an image body; a multipart batch (of any number of parts) answers `{"frames": [...]}` in order.'
                oneOf:
                  - {$ref: '#/components/schemas/TrackedFrame'}
                  - type: object
                    required: [frames]
                    additionalProperties: false
                    properties:
                      frames: {type: array, items: {$ref: '#/components/schemas/TrackedFrame'}}
              example: {frame: 1, positions: [0.0, 0.0, 0.0], stats: {iterations: 1, max_move: 1.0e-6, max_feature_error: 2.0e-6, converged: true, solve_ms: 3.1}, points: [[231.2, 150.8]], status: [corrected], confidence: [0.97]}
            application/octet-stream:
              schema: {type: string, contentMediaType: application/octet-stream}
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '406': {$ref: '#/components/responses/NotAcceptable'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/sessions/{id}/tracks/{track}/animation:
    parameters:
      - $ref: '#/components/parameters/SessionId'
      - $ref: '#/components/parameters/TrackId'
      - {name: fps, in: query, required: false, schema: {type: number, exclusiveMinimum: 0, maximum: 1000}, description: "Frames per second (default 25).", example: 25}
      - {name: encoding, in: query, required: false, schema: {type: string, enum: [frames, basis, rig]}, description: "Morph-target encoding (default basis; rig: the mesh's own morph targets driven by fitted weights, 422 without targets).", example: basis}
      - {name: tolerance, in: query, required: false, schema: {type: number, exclusiveMinimum: 0, maximum: 0.1}, description: "Basis tolerance, fraction of the diagonal (default 1e-4).", example: 0.0001}
    get:
      summary: The frames this track has answered, as one clip, without sending them again
      description: >-
        The track keeps its latest answered frames (`VISAGE_KEEP_TRACK_FRAMES`, default 1500, about 25 bytes
        a handle each) in the memory of the replica that answered them, for as long as the track is held
        there; they are solved again (warm-chained, to the solver's tolerance) into one clip, answered as
        `POST` answers. `from` and `to` pick frames by the numbers the answers gave them. The track's summary
        says what it keeps (`kept`). 409 when no kept frame is in the range (none yet, or the track was
        resumed on another replica or after a restart).
      operationId: getTrackAnimation
      parameters:
        - {name: from, in: query, required: false, schema: {type: integer, minimum: 1}, description: "The first frame's number (default the first kept)."}
        - {name: to, in: query, required: false, schema: {type: integer, minimum: 1}, description: "The last frame's number (default the last kept)."}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The clip.
          headers:
            x-frame-count: {schema: {type: integer}, description: "Frames in the clip."}
            x-frame-range: {schema: {type: string}, description: "The first and last frames' numbers, `first-last`."}
            x-morph-targets: {schema: {type: integer}, description: "Morph targets in the GLB."}
            x-max-error: {schema: {type: string}, description: "Largest vertex error against the solved frames, mesh units."}
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
            application/octet-stream:
              schema: {type: string, contentMediaType: application/octet-stream}
            application/json:
              schema:
                type: object
                required: [fps, frames]
                properties:
                  fps: {type: number}
                  frames: {type: array, items: {$ref: '#/components/schemas/FrameResult'}}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '406': {$ref: '#/components/responses/NotAcceptable'}
        '409': {$ref: '#/components/responses/Conflict'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
    post:
      summary: Track a batch of video frames and return the whole clip as one animated GLB
      description: A multipart/form-data body of frame images in order (or one image/png or image/jpeg body). Frames continue the track (and are kept, as for `/frames`). Output as for `/animations` (default model/gltf-binary).
      operationId: postTrackAnimation
      parameters:
        - $ref: '#/components/parameters/IdempotencyKey'
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              additionalProperties: {type: string, contentMediaType: image/png}
          image/png:
            schema: {type: string, contentMediaType: image/png}
          image/jpeg:
            schema: {type: string, contentMediaType: image/jpeg}
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '429': {$ref: '#/components/responses/TooManyRequests'}
        '200':
          description: The clip.
          headers:
            x-frame-count: {schema: {type: integer}, description: "Frames in the clip."}
            x-morph-targets: {schema: {type: integer}, description: "Morph targets in the GLB."}
            x-max-error: {schema: {type: string}, description: "Largest vertex error against the solved frames, mesh units."}
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
            application/octet-stream:
              schema: {type: string, contentMediaType: application/octet-stream}
            application/json:
              schema:
                type: object
                required: [fps, frames]
                properties:
                  fps: {type: number}
                  frames: {type: array, items: {$ref: '#/components/schemas/FrameResult'}}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
        '406': {$ref: '#/components/responses/NotAcceptable'}
        '413': {$ref: '#/components/responses/TooLarge'}
        '415': {$ref: '#/components/responses/UnsupportedMedia'}
        '422': {$ref: '#/components/responses/Invalid'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/samples/photo.png:
    get:
      summary: A real face photo to try face detection on
      description: A 320x240 crop of NASA's public-domain portrait of astronaut Eileen Collins (assets/photo/NOTICE).
      operationId: getSamplePhoto
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: The photo.
          content:
            image/png:
              schema: {type: string, contentMediaType: image/png}
  /v1/samples/{sample}/reference.png:
    parameters:
      - {$ref: '#/components/parameters/SampleName'}
    get:
      summary: A built-in sample face's neutral frame (640x480), the reference image of its sessions
      operationId: sampleReference
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: PNG.
          content:
            image/png:
              schema: {type: string, contentMediaType: image/png}
        '404': {$ref: '#/components/responses/NotFound'}
  /v1/samples/{sample}/frames/{file}:
    parameters:
      - {$ref: '#/components/parameters/SampleName'}
      - name: file
        in: path
        required: true
        description: "`N.png` (or `N.jpg`, JPEG at quality 90, as a camera or ffmpeg writes frames) for frame N of the scripted clip, 0 to 99 (25 fps: smile, open mouth, raised brows, blink, speech)."
        schema: {type: string, pattern: '^[0-9]{1,2}\.(png|jpg)$'}
        example: 12.png
      - {$ref: '#/components/parameters/SampleMotion'}
    get:
      summary: One rendered frame of the sample clip
      operationId: sampleFrame
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: PNG, or JPEG for `N.jpg`.
          content:
            image/png:
              schema: {type: string, contentMediaType: image/png}
            image/jpeg:
              schema: {type: string, contentMediaType: image/jpeg}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
  /v1/samples/{sample}/rigged.glb:
    parameters:
      - {$ref: '#/components/parameters/SampleName'}
    get:
      summary: The sample face as a rigged avatar (GLB with ARKit-named morph targets)
      description: |
        The sample face with nine demo morph targets named as ARKit's (jawOpen, mouthSmileLeft, mouthSmileRight,
        mouthPucker, mouthStretchLeft, browInnerUp, browDownLeft, browDownRight, noseSneerLeft), each the face's own
        deformation of a scripted motion of its 16 features. Upload it as a session's mesh (with the sample's
        features from `/v1/samples/{sample}/points`) to try `output: weights` and `encoding: rig` without an asset
        of your own. Built once per face (about a second).
      operationId: getSampleRigged
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: The rigged GLB.
          content:
            model/gltf-binary:
              schema: {type: string, contentMediaType: model/gltf-binary}
        '404': {$ref: '#/components/responses/NotFound'}
        '503': {$ref: '#/components/responses/Unavailable'}
  /v1/samples/{sample}/points:
    parameters:
      - {$ref: '#/components/parameters/SampleName'}
      - {$ref: '#/components/parameters/SampleMotion'}
    get:
      summary: Ground-truth feature positions of every frame of the sample clip
      operationId: samplePoints
      responses:
        '401': {$ref: '#/components/responses/Unauthorized'}
        '200':
          description: Pixels, y down, in feature order.
          content:
            application/json:
              schema:
                type: object
                required: [sample, motion, fps, frames, points, reference_points, features]
                properties:
                  sample: {type: string, enum: [face, procedural]}
                  motion: {type: string, enum: [none, head]}
                  vertices: {type: integer, description: "Vertex count of the face."}
                  fps: {type: number}
                  frames: {type: integer}
                  width: {type: integer}
                  height: {type: integer}
                  feature_names: {type: array, items: {type: string}}
                  features: {type: array, items: {type: integer}, description: "The 16 feature vertex ids."}
                  reference_points: {type: array, items: {type: array, items: {type: number}}}
                  points: {type: array, items: {type: array, items: {type: array, items: {type: number}}}}
              example: {sample: face, motion: none, vertices: 11248, fps: 25, frames: 100, width: 640, height: 480, feature_names: [brow_r_outer], features: [268], reference_points: [[203.7, 179.9]], points: [[[203.7, 179.9]]]}
        '400': {$ref: '#/components/responses/BadRequest'}
        '404': {$ref: '#/components/responses/NotFound'}
components:
  parameters:
    SampleName:
      name: sample
      in: path
      required: true
      description: "`face`: the ICT-FaceKit face (11,248 vertices, MIT); `procedural`: the generated face at the server's configured size."
      schema: {type: string, enum: [face, procedural]}
      example: face
    SampleMotion:
      name: motion
      in: query
      required: false
      description: "`head` turns the head (yaw ±20°, pitch ±8°, roll ±5°) and shifts it while the face performs the same expressions; `none` (default) keeps it still."
      schema: {type: string, enum: [none, head], default: none}
    SessionId:
      name: id
      in: path
      required: true
      description: Random 128-bit session id (32 hex digits).
      schema: {type: string}
      example: 3f6c2a9d0b7e4e41a2c85d1f90b3e7aa
    IdempotencyKey:
      name: Idempotency-Key
      in: header
      required: false
      description: "Names the batch (1 to 255 visible ASCII characters; e.g. the client's frame number). A batch with the same key as the track's last batch is a retry: it runs again from the state before that batch and gets the same frame numbers. A key that is empty or too long is a 400."
      schema: {type: string, minLength: 1, maxLength: 255, pattern: '^[\x21-\x7e]+$'}
      example: frame-000123
    TrackId:
      name: track
      in: path
      required: true
      description: Random track id (32 hex digits).
      schema: {type: string}
      example: 9c1d0a7e3b5f4e2a8d6c4b2a0e8f6d4c
  securitySchemes:
    apiKey:
      type: http
      scheme: bearer
      description: |
        An API key from the deployment's keys file (VISAGE_API_KEYS_FILE; `visage key --tenant NAME` makes one), sent
        as `Authorization: Bearer <key>`. Each key belongs to a tenant, which sees only its own sessions and tracks:
        another tenant's id answers 404 exactly as an absent one. With no keys file (the default on a loopback
        address) the service is open and every request is the one tenant `public`. Health, the page and this
        document are always open.
  responses:
    Unauthorized:
      description: No API key, or one that is not known (keys are configured). `WWW-Authenticate` carries the Bearer challenge (RFC 6750).
      headers:
        WWW-Authenticate: {schema: {type: string}, example: 'Bearer realm="visage", error="invalid_token"'}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Unauthorized, status: 401, detail: "this service needs an API key: send Authorization: Bearer <key>"}
    Forbidden:
      description: The key's role may not do this (`/metrics` is for admin keys).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Forbidden, status: 403, detail: "/metrics is for admin keys; this key's role is user"}
    TooManyRequests:
      description: A quota of the key's tenant is reached (sessions held, stored bytes, or frames a second); the detail names it. Retry after `Retry-After` seconds.
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Too Many Requests, status: 429, detail: "quota fps: tenant 'acme' may send 30 frames a second (burst 30); retry in 1 s"}
    BadRequest:
      description: Malformed request (JSON syntax, multipart framing, unparsable mesh file).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Bad Request, status: 400, detail: "request body: EOF while parsing a value at line 1 column 11"}
    NotFound:
      description: Unknown, deleted or evicted session (the detail says which).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Not Found, status: 404, detail: "session '0123' does not exist (it may have been deleted)"}
    NotAcceptable:
      description: No offered output type matches `Accept`.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Not Acceptable, status: 406, detail: "none of the Accept types can be produced; offered: application/json, application/octet-stream, model/gltf-binary"}
    TooLarge:
      description: Body, mesh or session over a configured limit.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Payload Too Large, status: 413, detail: "mesh: the mesh has 2500000 vertices, more than the limit of 2000000", pointer: mesh}
    UnsupportedMedia:
      description: Wrong Content-Type.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Unsupported Media Type, status: 415, detail: "Content-Type 'text/plain' is not accepted here; send application/json or multipart/form-data"}
    Invalid:
      description: Well-formed but invalid (wrong counts, out-of-range indices, NaN, singular configuration, external glTF resources).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Unprocessable Entity, status: 422, detail: "features[3] = 90210 is not a vertex of a 5023-vertex mesh", pointer: features}
    Conflict:
      description: The resource is not in a state that can answer (a track with no kept frames in the range).
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Conflict, status: 409, detail: "track '0123' has no kept frames in the range asked for; it holds frames 1 to 40"}
    StoreFull:
      description: The session store is at its byte limit (VISAGE_STORE_MAX_BYTES); nothing stored was dropped.
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Insufficient Storage, status: 507, detail: "the session store holds 10737000000 of its 10737418240 bytes; this definition needs 2100000 more; delete sessions or raise VISAGE_STORE_MAX_BYTES"}
    Unavailable:
      description: The job queue is full (retry after `Retry-After` seconds), the session store failed to read or write, or the service is shutting down.
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
          example: {type: about:blank, title: Service Unavailable, status: 503, detail: "256 of your jobs are already waiting for a CPU slot; retry shortly"}
  schemas:
    Health:
      type: object
      required: [status]
      properties:
        status: {type: string}
    Ready:
      type: object
      required: [status, sessions, session_bytes]
      properties:
        status: {type: string}
        sessions: {type: integer}
        session_bytes: {type: integer}
    Problem:
      type: object
      description: RFC 9457 problem details.
      required: [type, title, status, detail]
      properties:
        type: {type: string}
        title: {type: string}
        status: {type: integer}
        detail: {type: string, description: "What was wrong and where (field, index, value)."}
        pointer: {type: string, description: "The request field at fault."}
    FlatMesh:
      type: object
      required: [positions, indices]
      additionalProperties: false
      properties:
        positions: {type: array, items: {type: number}, description: "x0, y0, z0, x1, ... in mesh units (y up)."}
        indices: {type: array, items: {type: integer, minimum: 0}, description: "Three zero-based vertex indices per triangle, counter-clockwise seen from outside."}
        uvs: {type: array, items: {type: number}, description: "Optional u0, v0, u1, ... (glTF convention)."}
        morph_targets:
          type: array
          maxItems: 256
          description: "Optional morph targets (blendshapes) of the avatar: frames can then answer with their weights (output weights, encoding rig). At most 256, and at most 2^24 targets × vertices."
          items:
            type: object
            required: [name, positions]
            additionalProperties: false
            properties:
              name: {type: string, maxLength: 256, description: "The target's name (ARKit's 52 names make rig arkit)."}
              positions: {type: array, items: {type: number}, description: "dx0, dy0, dz0, ... : each vertex's displacement from the neutral at weight 1, mesh units (as glTF's POSITION targets)."}
    ProjectionFrame:
      type: object
      additionalProperties: false
      properties:
        right: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "Mesh direction of image +x (default [1, 0, 0])."}
        up: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "Mesh direction of image up (default [0, 1, 0]; image y points down)."}
    Options:
      type: object
      additionalProperties: false
      properties:
        domain: {type: string, enum: [dual, primal], description: "Laplacian domain (default dual)."}
        boundary: {type: string, enum: [fixed, drop], description: "Rows of faces with fewer than 3 neighbours (default fixed)."}
        constraints: {type: string, enum: [soft, hard], description: "Soft handle rows or hard elimination (default soft)."}
        handle_weight: {type: number, description: "w_h for soft handles (default 10)."}
        anchor_weight: {type: [number, 'null'], description: "Weight of anchor rows (default: handle_weight)."}
        regularizer: {type: number, description: "epsilon of the displacement regulariser (default 1e-6)."}
        tolerance: {type: number, description: "Convergence tolerance, fraction of the bounding-box diagonal (default 1e-5): the largest vertex move of the last step and the estimated distance to the fixed point must both fall under it."}
        stall_tolerance: {type: number, description: "Where the iteration map does not contract near a frame's answer (a fold), the precision the frame settles for: its steps under this fraction of the diagonal (default 5e-4, at least tolerance; at most 0.1). Equal to tolerance for the strict rule."}
        max_iterations: {type: integer, description: "Solves per frame at most (default 40; frames stop earlier once within the tolerance of the fixed point)."}
        weld_tolerance: {type: number, description: "Seam welding tolerance, fraction of the diagonal (default 1e-6; 0 = identical positions only)."}
        anderson_memory: {type: integer, description: "Anderson acceleration memory (default 5; 0 = plain iteration)."}
        cotan_clamp: {type: [number, 'null'], description: "Clamp cotangents in the primal domain."}
        ordering: {type: string, enum: [amd, nested_dissection], description: "Fill-reducing ordering of the factorisation (default amd)."}
        factor_precision: {type: string, enum: [single, double], description: "Storage of the Cholesky factor (default single: the f64 factor rounded to f32, applied only to corrections from f64 residuals, so answers are the f64 fixed point; double stores and applies f64)."}
        projection: {$ref: '#/components/schemas/ProjectionFrame'}
        scale: {type: [number, 'null'], description: "Mesh units per pixel, overriding f3/f2 from the mouth corners."}
    CreateSession:
      type: object
      additionalProperties: false
      properties:
        mesh: {$ref: '#/components/schemas/FlatMesh'}
        sample: {type: string, enum: [face, procedural], description: "Use a built-in sample face, with its features, reference points and reference image unless given: `face` is the ICT-FaceKit face (11,248 vertices), `procedural` the generated face (see vertices)."}
        vertices: {type: integer, minimum: 500, description: "Vertex count of `sample: procedural` (default: the server's VISAGE_SAMPLE_VERTICES, 13000); only with that sample. The generator lands within a few per cent."}
        features: {type: array, items: {type: integer, minimum: 0}, description: "Feature vertex indices in upload order (16 in the paper)."}
        mouth_corners: {type: array, items: {type: integer, minimum: 0}, minItems: 2, maxItems: 2, description: "Positions in features of the two mouth corners (scale f3/f2)."}
        reference_points: {type: array, items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}, description: "The features on the neutral video frame, pixels (y down), in feature order."}
        anchors:
          description: "\"auto\" (default): hold the skull, scalp and neck at rest (vertices geodesically farther from every handle than the handle layout's radius); or a list of vertices held softly at rest ([] holds nothing, the behaviour before auto)."
          oneOf:
            - {type: string, enum: [auto]}
            - {type: array, items: {type: integer, minimum: 0}}
        landmarks: {$ref: '#/components/schemas/Landmarks'}
        head_pose: {type: string, enum: [remove, ignore], description: "remove (default): fit the head's rigid motion to each frame of points, jointly with a learned expression model at the handles (so an expression is not read as head motion), and transfer expression only; ignore: the paper's behaviour (every motion is expression; with 3D landmarks and a 3D reference the depth change is kept). Sessions with fewer than 4 points cannot fit a pose: there the default steps back to ignore (the summary says so), and an explicit remove is refused with 422."}
        neutral: {type: string, enum: [estimate, reference], description: "How the neutral face is had from the reference frame. estimate: the reference's expression is fitted with the shipped expression model (jointly with its head pose) and taken away, so a clip that starts mid-word still has a neutral; the person's own face shape (what the model does not explain) is kept. reference: the reference frame is the neutral (the paper's). Default: estimate when the reference was detected (the face found on reference_image, or a landmarks track's first frame); reference when the client gives reference_points or landmarks.reference. An explicit estimate is refused with 422 where the reference's head pose cannot be fitted (fewer than 4 points). The summary's neutral reports the estimate."}
        camera: {$ref: '#/components/schemas/Camera'}
        smoothing: {$ref: '#/components/schemas/Smoothing'}
        pose_smoothing: {$ref: '#/components/schemas/PoseSmoothing'}
        expression_drift: {$ref: '#/components/schemas/ExpressionDrift'}
        implausible_fraction: {type: number, exclusiveMinimum: 0, maximum: 10, description: "A frame is flagged implausible when a handle moves more than this fraction of the handles' bounding-box diagonal (default 0.25)."}
        options: {$ref: '#/components/schemas/Options'}
        gltf_mesh: {type: integer, minimum: 0, description: "For glTF uploads, use only this mesh index."}
        reference_image: {type: string, description: "The neutral video frame (PNG or JPEG) in base64, for image tracks; as multipart, a part 'reference_image'. The sample face brings its own."}
    Landmarks:
      type: object
      additionalProperties: false
      required: [scheme]
      description: "A detector's points become the session's handles. mediapipe: 478 points (the 10 iris points are ignored), found on the mesh automatically from the 16 features unless vertices are given; ibug68 (68 points) and custom need vertices. reference is required except for mediapipe, whose neutral can come from face detection (the face on reference_image, or a detection track's first frame)."
      properties:
        scheme: {type: string, enum: [mediapipe, ibug68, custom]}
        vertices: {type: array, items: {type: [integer, 'null'], minimum: 0}, description: "Per point, its vertex (null: not attached)."}
        reference: {type: array, items: {type: [array, 'null'], items: {type: number}, minItems: 2, maxItems: 3}, description: "The neutral frame's points: [x, y] or [x, y, z] pixels, y down, z in pixels negative toward the camera (MediaPipe: x = x_norm·width, y = y_norm·height, z = z_norm·width)."}
        mouth_corners: {type: array, items: {type: integer, minimum: 0}, minItems: 2, maxItems: 2, description: "The mouth corners as point ids (custom only; mediapipe uses 61 and 291, ibug68 48 and 54)."}
    Camera:
      type: object
      additionalProperties: false
      required: [focal_px]
      description: "A pinhole camera: the pose fit becomes full perspective."
      properties:
        focal_px: {type: number, exclusiveMinimum: 0, description: "Focal length, pixels."}
        center: {type: array, items: {type: number}, minItems: 2, maxItems: 2, description: "Principal point, pixels (default: the reference image's centre; required without a reference image)."}
    Smoothing:
      description: "One-Euro filter settings for point and landmark input (off by default, so that a frame is a pure function of its input); true = the recommended settings, false = off."
      oneOf:
        - type: boolean
        - type: object
          additionalProperties: false
          properties:
            min_cutoff: {type: number, description: "Hz (default 1.0)."}
            beta: {type: number, description: "Hz per pixel/s (default 0.01)."}
            d_cutoff: {type: number, description: "Hz (default 1.0)."}
            rate: {type: number, description: "Frames per second when frames carry no time (default 30)."}
    PoseSmoothing:
      description: "A temporal prior on a stream's reported head pose (head_pose remove; off by default): the head pose a frame answers (and a GLB's root node) is One-Euro filtered, so a still head does not shake with its landmarks' noise. The expression is still taken in each frame's own fitted head frame (filtering the pose before that was measured to leave the rigid part of the landmarks' noise in the mesh). The settings are those of Smoothing and mean the same in pixels: the rotation is filtered as the arc it moves the face's points through, the translation as it is, the scale as the face's growth. A fast head turn keeps little lag (beta). true = the recommended settings, false = off (a frame's own false overrides the session's default)."
      oneOf:
        - type: boolean
        - type: object
          additionalProperties: false
          properties:
            min_cutoff: {type: number, description: "Hz (default 1.0)."}
            beta: {type: number, description: "Hz per pixel/s (default 0.01)."}
            d_cutoff: {type: number, description: "Hz (default 1.0)."}
            rate: {type: number, description: "Frames per second when frames carry no time (default 30)."}
    ExpressionDrift:
      description: "A temporal prior on the expression fitted with the head pose, for the points of a dense session (at least 4 numbers per expression component, e.g. MediaPipe's 478 or iBUG's 68, in 2D or 3D; head_pose remove): a ridge toward the stream's previous coefficients, as strong as the frame's points are noisy (clean points are not held back), which steadies the pose and the depth 2D points cannot show; the points' own motion still reaches the mesh each frame. The number is how far a coefficient may move in one frame at 30 frames/s, as a fraction of its prior scale (it grows with the square root of the time between frames; after 1 s without a frame the stream starts afresh). On by default (0.1) for frames with a stream key, batches and clips; a frame without a stream key is always fitted on its own. true = the default, false = off (a frame's own false overrides the session's)."
      oneOf:
        - type: boolean
        - {type: number, exclusiveMinimum: 0, maximum: 100}
    HeadPose:
      type: object
      required: [rotation, translation, scale]
      description: "The head's rigid motion relative to the reference frame: the posed head is R·p + t in mesh coordinates."
      properties:
        rotation: {type: array, items: {type: number}, minItems: 4, maxItems: 4, description: "Unit quaternion [x, y, z, w]."}
        translation: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "Mesh units (weak perspective: no depth component)."}
        scale: {type: number, description: "Image scale relative to the reference frame."}
    SessionSummary:
      type: object
      required: [id, uploaded_vertices, welded_vertices, solve_vertices, triangles, components, held_components, features, anchors, factor_nnz, factor_bytes, session_bytes, build_ms]
      properties:
        id: {type: string}
        uploaded_vertices: {type: integer}
        welded_vertices: {type: integer, description: "Referenced vertices after welding seam copies."}
        solve_vertices: {type: integer, description: "Vertices of components that hold features."}
        triangles: {type: integer}
        components: {type: integer}
        held_components: {type: array, items: {type: integer}, description: "Vertex counts of components without features, held at rest (eyeballs, teeth)."}
        features: {type: integer}
        anchors: {type: integer}
        factor_nnz: {type: integer}
        factor_bytes: {type: integer}
        session_bytes: {type: integer}
        degenerate_triangles: {type: integer}
        collapsed_triangles: {type: integer}
        boundary_edges: {type: integer}
        nonmanifold_edges: {type: integer}
        tolerance: {type: number, description: "Absolute tolerance, mesh units."}
        contraction_rate: {type: number, description: "Contraction rate ρ of the iteration map, measured at build (12 solves, 24 with a slow region); the stopping test's bound on the distance to the fixed point."}
        plain_contraction_rate: {type: number, description: "The plain map's rate, before the slow region's Newton block; equal to contraction_rate without one."}
        response_columns: {type: integer, description: "Handle coordinates (3 per feature) whose effect on the fixed point the build measured, so that a frame starts where the surface will turn (sessions with up to 32 features; 0 otherwise). Like the slow region it changes how many solves a frame takes, not the result."}
        slow_region_vertices: {type: integer, description: "Vertices of the slow region (where the plain map converges slowly, found at build) whose damped Newton block each iteration applies; 0 when the slow modes are not local. Answers are the same fixed point either way: it changes how many solves a frame takes, not the result."}
        sample: {type: [string, 'null'], enum: [face, procedural, null], description: "The built-in sample the session was made from, if any."}
        source_format: {type: string, enum: [mesh, gltf]}
        has_reference_points: {type: boolean}
        has_reference_image: {type: boolean}
        morph_targets: {type: array, items: {type: string}, description: "The mesh's own morph targets (glTF targets named by mesh.extras.targetNames, target_k when unnamed; targets of one name on several glTF meshes are one), in the order of every weights array."}
        rig: {type: [string, 'null'], enum: [arkit, custom, null], description: "arkit when all 52 ARKit blendshape names are among morph_targets (any case; prefixes such as blendShape1. dropped; _L/_R read as Left/Right), custom for other targets, null without."}
        points: {type: integer, description: "Points a frame gives (features, or the landmark scheme's points)."}
        feature_vertices: {type: array, items: {type: integer}, description: "The feature vertex ids (upload order), so a client can recreate the session."}
        mouth_corners: {type: array, items: {type: integer}, minItems: 2, maxItems: 2, description: "Positions in feature_vertices of the mouth corners."}
        reference_points: {type: [array, 'null'], items: {type: array, items: {type: number}}, description: "The features on the neutral frame, pixels (y down)."}
        anchors_mode: {type: string, enum: [auto, list]}
        head_pose: {type: string, enum: [remove, ignore]}
        neutral: {$ref: '#/components/schemas/Neutral'}
        landmarks:
          type: [object, 'null']
          properties:
            scheme: {type: string, enum: [mediapipe, ibug68, custom]}
            points: {type: integer}
            attached: {type: integer}
            dropped: {type: integer, description: "Points that fell off the mesh."}
            ignored: {type: integer, description: "Points the scheme ignores (MediaPipe's irises)."}
            fit:
              type: [object, 'null']
              description: "The automatic correspondence: RMS distance of the fitted canonical face to its attachment points and of the 16 features after the similarity alone (mesh units), and its time."
              properties:
                residual_rms: {type: number}
                alignment_rms: {type: number}
                ms: {type: number}
            attachments:
              type: array
              items:
                oneOf:
                  - {type: 'null'}
                  - {type: object, required: [vertex], properties: {vertex: {type: integer}}}
                  - {type: object, required: [triangle, weights], properties: {triangle: {type: array, items: {type: integer}}, weights: {type: array, items: {type: number}}}}
        build_ms: {type: number}
        timings:
          type: object
          properties:
            weld_ms: {type: number}
            operators_ms: {type: number}
            assembly_ms: {type: number}
            symbolic_ms: {type: number}
            numeric_ms: {type: number}
            contraction_ms: {type: number}
            response_ms: {type: number, description: "Measuring the start response (response_columns)."}
            total_ms: {type: number}
    FrameRequest:
      type: object
      additionalProperties: false
      description: "Exactly one of points, displacements, displacements_3d, landmarks. Values far beyond the frame or the face are a 422 naming the field and index: pixel values (points, landmarks, displacements) beyond 100 × the reference image's larger side (or, without one, 100 × the diagonal of the reference points; 10^6 px without either), displacements_3d beyond 100 × the face's size (the handles' bounding-box diagonal, mesh units). A value of the wrong shape is a 422 whose detail and pointer name it (points[5])."
      oneOf:
        - {required: [points]}
        - {required: [displacements]}
        - {required: [displacements_3d]}
        - {required: [landmarks]}
      properties:
        points: {type: array, items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}, description: "Tracked feature points, pixels (y down)."}
        displacements: {type: array, items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}, description: "Points minus reference points, pixels (y down)."}
        displacements_3d: {type: array, items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}, description: "Feature displacements in mesh units."}
        landmarks: {type: array, items: {type: [array, 'null'], items: {type: number}, minItems: 2, maxItems: 3}, description: "Detector points, [x, y] or [x, y, z] pixels (all with depth or none), null when missed."}
        presence: {type: array, items: {type: boolean}, description: "Per point, false when the detector missed it (with points or landmarks)."}
        exaggeration: {type: [number, 'null'], minimum: -10, maximum: 10, description: "Exaggeration ratio r (default 1, in [-10, 10])."}
        warm_start: {type: boolean, description: "Start from the stream's recent frame (default true)."}
        smoothing: {$ref: '#/components/schemas/Smoothing'}
        pose_smoothing: {$ref: '#/components/schemas/PoseSmoothing'}
        expression_drift: {$ref: '#/components/schemas/ExpressionDrift'}
        time: {type: number, description: "Capture time, seconds (for smoothing and pose_smoothing; default one frame period after the last)."}
        stream: {type: string, maxLength: 128, description: "A client's stream key: frames with the same key share warm starts and smoothing state."}
        output: {type: string, enum: [positions, weights], description: "positions (default): the solved mesh (plus weights in JSON when the mesh has morph targets); weights: only the mesh's own morph-target weights (422 without morph targets). /frames only: a clip's frames use encoding rig (422 here)."}
    AnimationRequest:
      type: object
      required: [frames]
      additionalProperties: false
      properties:
        fps: {type: [number, 'null'], exclusiveMinimum: 0, maximum: 1000, description: "Frames per second (default 25)."}
        frames: {type: array, minItems: 1, items: {$ref: '#/components/schemas/FrameRequest'}, description: "At most VISAGE_MAX_ANIMATION_FRAMES (default 3000) entries."}
        encoding: {type: string, enum: [frames, basis, rig], description: "Morph-target encoding (default basis); rig: the mesh's own morph targets driven by fitted weights, no new targets (422 without morph targets)."}
        tolerance: {type: [number, 'null'], exclusiveMinimum: 0, maximum: 0.1, description: "Largest vertex error of the basis encoding, fraction of the bounding-box diagonal (default 1e-4)."}
        exaggeration: {type: [number, 'null'], minimum: -10, maximum: 10, description: "Exaggeration for frames that give none (default 1)."}
    Neutral:
      type: [object, 'null']
      description: "How the neutral face was had from the reference frame; null before there is one (a landmarks track before its first face)."
      required: [mode, expression]
      properties:
        mode: {type: string, enum: [estimate, reference]}
        expression:
          type: [object, 'null']
          description: "The reference's estimated expression (mode estimate; null with reference, or when it could not be fitted with the default mode)."
          required: [coefficients, size, residual]
          properties:
            coefficients: {type: array, items: {type: number}, description: "Per component of the shipped expression model (15, largest first), its coefficient, mouth widths."}
            size: {type: number, description: "RMS over the handles of the expression taken away, mesh units."}
            residual: {type: number, description: "RMS over the handles of what the model leaves of the reference's offset from the mesh, mesh units: the person's own face shape (kept in the neutral) and expression the model cannot explain."}
      example: {mode: estimate, expression: {coefficients: [0.18, 0.02, -0.05, 0.78, 0.87, 0.0, 0.0, 0.0, -0.19, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], size: 0.305, residual: 0.621}}
    CreateTrack:
      type: object
      additionalProperties: false
      properties:
        method: {type: string, enum: [landmarks, lk], description: "landmarks: face detection and 468 landmarks on every frame; lk: the paper's Lucas-Kanade from the reference points. Default: lk when the client gave the reference points, else landmarks."}
        reference: {type: string, enum: [session, first_frame], description: "landmarks tracks only: where the track's reference frame comes from. session: the session's reference (422 when it has none); first_frame: the track's first frame with a face, even when the session has a reference (a webcam's face is not the reference image's); a detected frame, so its neutral is estimated unless the session chose neutral reference. Default: session when the session has a reference, else first_frame. 422 with method lk."}
        neutral: {type: string, enum: [session, first_frame], deprecated: true, description: "The former name of reference, still taken."}
        neutral_refine: {type: boolean, description: "landmarks tracks only (422 with lk, with reference session, or on a session with neutral reference): the track's neutral moves on to a calmer frame of the same face when one comes: a frame whose estimated expression is under 0.8 of the current neutral's, that fits no worse and whose face is the same (a scene cut to another face is not taken). Head poses stay relative to the first reference. Each move counts a revision (stats.neutral_revision); the refined neutral is part of the track's stored state. Default false."}
    LandmarksResult:
      type: object
      required: [width, height, faces]
      properties:
        width: {type: integer}
        height: {type: integer}
        faces:
          type: array
          items:
            type: object
            required: [score, box, presence, landmarks]
            properties:
              score: {type: number, minimum: 0, maximum: 1, description: "The detector's score."}
              box: {type: array, items: {type: number}, minItems: 4, maxItems: 4, description: "[x0, y0, x1, y1], pixels, the detector's box."}
              presence: {type: number, minimum: 0, maximum: 1, description: "The landmark model's face presence (faces under 0.5 are dropped)."}
              landmarks: {type: array, items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}, description: "MediaPipe's 468 face landmarks (468 entries; the example shows two), [x, y, z]: pixels, y down; z = z_norm x width, negative toward the camera."}
    TrackSummary:
      type: object
      required: [id, frames, points, status]
      properties:
        id: {type: string}
        method: {type: string, enum: [landmarks, lk]}
        reference: {type: string, enum: [session, first_frame], description: "landmarks tracks: where the reference frame comes from, the session's reference or the track's first frame with a face."}
        neutral: {$ref: '#/components/schemas/Neutral'}
        neutral_refine: {type: boolean, description: "landmarks tracks: whether the neutral is refined from calmer frames."}
        neutral_revision: {type: integer, minimum: 0, description: "landmarks tracks: how many times the neutral was refined."}
        frames: {type: integer}
        points: {type: array, items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}}
        status: {type: array, items: {$ref: '#/components/schemas/PointStatus'}}
        confidence: {$ref: '#/components/schemas/Confidences'}
        texture:
          type: array
          items: {type: [number, 'null'], minimum: 0}
          description: "Per point: its trackability in the reference image, the smaller eigenvalue of the structure tensor of its 15x15 window (Shi and Tomasi) divided by the median over the track's points (1: a typical point of this face; 0: a flat window; null: no reference position). A point under 0.12 has too little texture to be followed by its appearance: it is predicted in every frame from the head's pose and its textured neighbours, and is missing for the mesh, instead of reporting drift as expression. Put such a point on texture (a brow, not the bare skin under it) to have it measured."
    PointStatus:
      type: string
      enum: [tracked, corrected, predicted, lost, detected, missing]
      description: "landmarks tracks: detected (given by the landmark model on this frame) or missing (no face, or a point the model has not: the mediapipe scheme's 10 iris points). lk tracks: tracked: followed from the previous frame, not confirmed against the reference (its appearance changed); corrected: registered against its reference patch warped by the face's motion (drift corrected, or re-acquired); predicted: not found, or on a flat window (see texture), placed by the head's pose and its neighbours' motion, missing for the mesh; lost: not found and no prediction, missing for the mesh."
    Confidences:
      type: array
      items: {type: number, minimum: 0, maximum: 1}
      description: "Per point: normalised cross-correlation with its reference template (0 for predicted and lost points)."
    TrackedFrame:
      type: object
      required: [frame, stats, points, status]
      properties:
        frame: {type: integer, description: "Frames of the track processed so far, this one included."}
        positions: {type: array, items: {type: number}, description: "Absent with output weights."}
        weights: {$ref: '#/components/schemas/Weights'}
        stats: {$ref: '#/components/schemas/FrameStats'}
        points: {type: array, items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}}
        status: {type: array, items: {$ref: '#/components/schemas/PointStatus'}}
        confidence: {$ref: '#/components/schemas/Confidences'}
        face:
          description: "landmarks tracks: the face found, null when none."
          oneOf:
            - {type: 'null'}
            - type: object
              required: [score, box, detected]
              properties:
                score: {type: number, minimum: 0, maximum: 1, description: "The landmark model's face presence."}
                box: {type: array, items: {type: number}, minItems: 4, maxItems: 4, description: "The landmarks' box [x0, y0, x1, y1], pixels."}
                detected: {type: boolean, description: "The detector ran on this frame (the first, or after the face was lost)."}
        landmarks:
          description: "landmarks tracks: the 468 landmarks [x, y, z] (pixels, y down, z at the scale of x, negative toward the camera), null without a face."
          oneOf:
            - {type: 'null'}
            - {type: array, items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}}
    FrameStats:
      type: object
      required: [iterations, max_move, max_feature_error, converged, solve_ms]
      properties:
        iterations: {type: integer, description: "Linear solves used."}
        max_move: {type: number, description: "Largest vertex move of the last step, mesh units."}
        fixed_point_distance: {type: [number, 'null'], description: "Estimated distance of the answer from the fixed point, mesh units: 2·max_move·ρ/(1−ρ) with ρ the session's contraction_rate, or, when smaller, the Anderson secants' estimate (the part of the residual they explain, plus the rate's bound on the rest). Converged frames have it under the tolerance, so the same input gives the same answer within the tolerance whatever came before."}
        max_feature_error: {type: number, description: "Largest feature-to-target distance, mesh units."}
        converged: {type: boolean, description: "The frame met its stopping rule before the iteration cap: settled is fixed_point (max_move and fixed_point_distance under the tolerance) or stalled."}
        settled: {type: string, enum: [fixed_point, stalled, capped, recovered], description: "How the iteration ended. fixed_point: within the tolerance of its fixed point. stalled: the map does not contract near the answer (a fold, such as a mouth corner pushed into the lips, circles its fixed point), and the steps stayed under options.stall_tolerance. capped: the iteration cap came first; the answer is the iterate with the smallest step. recovered: the iteration grew and restarted once from its best iterate with the plain map; the answer is the best iterate (or, with implausible_reason diverged, the stream's last good mesh). Every answer is finite and within ten bounding-box diagonals of the mesh's centre."}
        solve_ms: {type: number}
        head_pose: {oneOf: [{type: 'null'}, {$ref: '#/components/schemas/HeadPose'}]}
        pose_rms_px: {type: [number, 'null'], description: "Pose-fit RMS over the rigid points, pixels."}
        outliers: {type: array, items: {type: integer}, description: "Points the pose fit treated as outliers (usually those that moved with expression)."}
        missing: {type: array, items: {type: integer}, description: "Points missing in this frame."}
        expression_share: {type: [number, 'null'], minimum: 0, maximum: 1, description: "With head_pose remove: the share of the handles' head-frame motion that the expression model explains, 1 − Σ|q − Bc|² / Σ|q|² (the model is fitted jointly with the pose, or, with fewer than 42 points in 2D, at the plain fit's pose for the expression's depth); null when no pose was fitted or the frame has fewer than 28 points in 3D, where the plain robust fit runs alone."}
        expression_residual: {type: [number, 'null'], description: "With head_pose remove: RMS over the handles of the motion the expression model leaves, mesh units (it still goes to the mesh); null as for expression_share."}
        max_displacement: {type: number, description: "Largest handle displacement, mesh units."}
        implausible: {type: boolean, description: "The answer should not be trusted; implausible_reason says why."}
        implausible_reason: {type: [string, 'null'], enum: [displacement, diverged, null], description: "displacement: the largest displacement is over implausible_fraction of the face (tracking has probably failed). diverged: the solve diverged even from rest with the plain map; the answer is the stream's last good mesh (the rest mesh before any), and the stream's solver state was reset so the next frame starts clean."}
        weights_residual_rms: {type: number, description: "What the fitted weights leave unexplained: area-weighted RMS over the vertices the targets move, mesh units (with weights)."}
        weights_ms: {type: number, description: "Time of the weight fit, ms (with weights)."}
        face: {type: boolean, description: "landmarks tracks: whether a face was found on this frame."}
        neutral_revision: {type: integer, minimum: 0, description: "landmarks tracks: the revision of the neutral this frame was solved against (0: the first reference; see neutral_refine)."}
        pose_held: {type: boolean, description: "This frame's pose fit was not trusted (fewer than 4 rigid points present, or more than 75° or a factor 4 of scale from the reference), so the stream's previous pose was used."}
    Weights:
      type: array
      items: {type: number, minimum: 0, maximum: 1}
      description: "One weight per morph target of the mesh, in the summary's morph_targets order: the bounded least-squares fit of the targets to the solved mesh (present when the mesh has morph targets)."
    FrameBatch:
      type: object
      additionalProperties: false
      required: [frames]
      description: "Frames of one stream, solved in order in one job."
      properties:
        frames: {type: array, minItems: 1, items: {$ref: '#/components/schemas/FrameRequest'}, description: "The frames, each as a single /frames request (without stream and output, which are the batch's: 422 in a frame)."}
        stream: {type: string, maxLength: 128, description: "The stream the frames continue (as a single frame's stream key)."}
        output: {type: string, enum: [positions, weights], description: "positions (default) or weights, for every frame."}
        exaggeration: {type: [number, 'null'], minimum: -10, maximum: 10, description: "Exaggeration for frames that give none (default 1)."}
    FrameBatchResult:
      type: object
      required: [frames]
      properties:
        frames: {type: array, items: {$ref: '#/components/schemas/FrameResult'}, description: "One answer per frame, in order."}
    FrameResult:
      type: object
      required: [stats]
      properties:
        positions: {type: array, items: {type: number}, description: "x0, y0, z0, ... in uploaded vertex order, mesh units (absent with output weights)."}
        weights: {$ref: '#/components/schemas/Weights'}
        stats: {$ref: '#/components/schemas/FrameStats'}
