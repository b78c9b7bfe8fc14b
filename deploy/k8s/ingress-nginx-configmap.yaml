# ingress-nginx controller settings: the map that turns /v1/sessions/{id}/... into the hash key used by
# the visage Ingress (upstream-hash-by). Merge into the controller's ConfigMap (its name depends on how
# the controller was installed; ingress-nginx-controller in the ingress-nginx namespace by default).
# Paths without a session id (create, samples, health) spread by request id.
apiVersion: v1
kind: ConfigMap
metadata:
  name: ingress-nginx-controller
  namespace: ingress-nginx
data:
  http-snippet: |
    map $uri $visage_session {
        "~^/v1/sessions/(?<sid>[0-9a-f]{32})(/|$)" $sid;
        default $request_id;
    }
