# kubectl apply -k deploy/k8s   (kubectl kustomize deploy/k8s shows what it applies)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - envoy-deployment.yaml
configMapGenerator:
  - name: symscape-envoy
    files:
      - envoy.yaml
