apiVersion: v1
kind: Service
metadata:
  name: sensloc
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # HTTP/2 cleartext: lets mesh/ingress controllers that read appProtocol speak gRPC to it.
      appProtocol: kubernetes.io/h2c
